"""Reading and writing episode datasets in HM3D-OVON's layout, as OVON releases them.

A split lives in ``<root>/<split>/`` as one ``content/<scene>.json.gz`` per scene, each holding
``episodes`` and ``goals_by_category``. The reader follows OVON's own loader and measures
(``ovon/dataset/ovon_dataset.py``, ``ovon/measurements/nav.py``) and habitat-lab's ObjectNav
dataset, so the released files load as they are:

- goals are keyed ``<basename(scene_id)>_<category>`` (``TEEsavR23oF.basis.glb_couch``); for the
  embedded benchmark, whose scene ids have no directory or extension, that is ``seen-000_bed``;
- ``object_id`` is OVON's string ``<category>_<semantic id>`` (``couch_41``: the id is the line of
  the scene's ``semantic.txt``) or habitat-lab's plain integer;
- an episode's ``children_object_categories`` add the goals (and so the view points) of those
  categories in the same scene, as OVON's distance and success count them; a child with no goals
  in the file is skipped, as OVON skips it;
- every other field (``shortest_paths``, ``scene_dataset_config``, view-point ``iou``, the
  category maps, ...) is ignored.

Episode ids restart at "0" in every OVON scene file, so an episode is identified by its scene
and its id: a pooled split names it ``<scene>:<id>`` (``TEEsavR23oF:17``). An id that already
begins with its scene's name (the embedded benchmark's ``seen-000-003``) is unique across the
split as it is and is kept, so result lines stored before this reader existed stay valid.

Files are written with a zero gzip timestamp so that equal datasets are equal bytes.
"""

from __future__ import annotations

import gzip
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from softnav.errors import SoftNavError
from softnav.types import EpisodeSpec, GoalInstance


class EpisodeFileError(SoftNavError, ValueError):
    """An episode file is missing, unreadable or lacks a key OVON's layout requires."""


EPISODE_KEYS = ("episode_id", "scene_id", "start_position", "start_rotation", "object_category", "info")
GOAL_KEYS = ("object_id", "position", "view_points")


def content_path(root: Path, split: str, scene_id: str) -> Path:
    return Path(root) / split / "content" / f"{scene_id}.json.gz"


def write_scene_episodes(
    path: Path, episodes: list[dict[str, Any]], goals_by_category: dict[str, list[dict[str, Any]]], **extra: Any
) -> None:
    """Write one scene's episodes and goals (plus any top-level `extra` keys), atomically and
    byte-deterministically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = json.dumps({"episodes": episodes, "goals_by_category": goals_by_category, **extra}, sort_keys=True)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as handle:
        handle.write(payload.encode("utf-8"))
    tmp.replace(path)


def scene_name(scene_id: str) -> str:
    """The scene's own name: its file name up to the first dot (``TEEsavR23oF``, ``seen-000``)."""
    return os.path.basename(scene_id).split(".")[0]


def goals_key(scene_id: str, category: str) -> str:
    """OVON's key into goals_by_category: the scene's file name, then the category."""
    return f"{os.path.basename(scene_id)}_{category}"


def pooled_episode_id(scene_id: str, episode_id: str) -> str:
    """The id that keeps an episode unique in a split pooled from many scene files."""
    name = scene_name(scene_id)
    return episode_id if episode_id.startswith((f"{name}-", f"{name}:")) else f"{name}:{episode_id}"


def parse_object_id(value: Any) -> int:
    """The semantic instance id of a goal: OVON's ``"couch_41"`` -> 41, habitat-lab's 41 -> 41."""
    if isinstance(value, bool):
        raise ValueError(f"object_id {value!r} is a bool")
    if isinstance(value, int):
        number = value
    elif isinstance(value, str) and value.rsplit("_", 1)[-1].isdigit():
        number = int(value.rsplit("_", 1)[-1])
    else:
        raise ValueError(f"object_id {value!r}: expected an integer or OVON's '<category>_<semantic id>'")
    if number < 1:
        raise ValueError(f"object_id {value!r}: semantic ids start at 1")
    return number


class _Reader:
    """One scene file: each goals key is resolved once, on the first episode that needs it, so an
    error names that episode as well as the file and the key."""

    def __init__(self, path: Path, data: dict[str, Any]) -> None:
        self.path = path
        self.goals_by_category = data["goals_by_category"]
        self._goals: dict[str, list[GoalInstance]] = {}

    def fail(self, where: str, message: str) -> EpisodeFileError:
        return EpisodeFileError(f"{self.path}: {where}: {message}")

    def require(self, mapping: Any, keys: tuple[str, ...], where: str, what: str) -> None:
        if not isinstance(mapping, dict):
            raise self.fail(where, f"{what} is {type(mapping).__name__}, expected an object")
        missing = [key for key in keys if key not in mapping]
        if missing:
            raise self.fail(where, f"{what} lacks key(s) {missing}")

    def vector(self, value: Any, length: int, where: str, key: str) -> tuple[float, ...]:
        try:
            out = tuple(float(v) for v in value)
        except (TypeError, ValueError):
            raise self.fail(where, f"{key} is {value!r}, expected {length} numbers") from None
        if len(out) != length or not all(np.isfinite(out)):
            raise self.fail(where, f"{key} is {value!r}, expected {length} finite numbers")
        return out

    def goals(self, key: str, where: str) -> list[GoalInstance]:
        if key in self._goals:
            return self._goals[key]
        entries = self.goals_by_category[key]
        if not isinstance(entries, list) or not entries:
            raise self.fail(where, f"goals_by_category['{key}'] holds no goals")
        out = []
        for g, goal in enumerate(entries):
            gkey = f"goals_by_category['{key}'][{g}]"
            self.require(goal, GOAL_KEYS, where, gkey)
            try:
                object_id = parse_object_id(goal["object_id"])
            except ValueError as err:
                raise self.fail(where, f"{gkey}.{err}") from None
            views = goal["view_points"]
            if not isinstance(views, list) or not views:
                raise self.fail(where, f"{gkey}.view_points is empty: a goal has no view points to reach")
            points = []
            for v, view in enumerate(views):
                vkey = f"{gkey}.view_points[{v}]"
                self.require(view, ("agent_state",), where, vkey)
                self.require(view["agent_state"], ("position",), where, f"{vkey}.agent_state")
                points.append(self.vector(view["agent_state"]["position"], 3, where, f"{vkey}.agent_state.position"))
            out.append(
                GoalInstance(
                    object_id=object_id,
                    position=np.asarray(self.vector(goal["position"], 3, where, f"{gkey}.position")),
                    view_points=np.asarray(points, dtype=np.float64),
                )
            )
        self._goals[key] = out
        return out

    def episode(self, index: int, episode: Any, split: str) -> EpisodeSpec:
        where = f"episode {index}"
        raw_id = episode.get("episode_id") if isinstance(episode, dict) else None
        if isinstance(raw_id, (str, int)) and not isinstance(raw_id, bool) and raw_id != "":
            where = f"episode {index} (episode_id {str(raw_id)!r})"
        self.require(episode, EPISODE_KEYS, where, "the episode")
        if isinstance(raw_id, bool) or not isinstance(raw_id, (str, int)) or raw_id == "":
            raise self.fail(where, f"episode_id is {raw_id!r}, expected a non-empty string or an integer")
        scene_id, category = episode["scene_id"], episode["object_category"]
        for key, value in (("scene_id", scene_id), ("object_category", category)):
            if not isinstance(value, str) or not value:
                raise self.fail(where, f"{key} is {value!r}, expected a non-empty string")
        self.require(episode["info"], ("geodesic_distance",), where, "info")
        geodesic = self.vector([episode["info"]["geodesic_distance"]], 1, where, "info.geodesic_distance")[0]
        rotation = self.vector(episode["start_rotation"], 4, where, "start_rotation")
        if abs(rotation[0]) > 1e-6 or abs(rotation[2]) > 1e-6:
            raise self.fail(where, f"start_rotation {list(rotation)} is not a rotation about +y ([0, s, 0, c])")
        key = goals_key(scene_id, category)
        if key not in self.goals_by_category:
            raise self.fail(
                where, f"object_category '{category}' has no goals: key '{key}' is absent from goals_by_category"
            )
        goals = list(self.goals(key, where))
        children = episode.get("children_object_categories") or []
        if not isinstance(children, list) or not all(isinstance(c, str) for c in children):
            raise self.fail(where, f"children_object_categories is {children!r}, expected a list of names")
        for child in children:
            child_key = goals_key(scene_id, child)
            if child_key in self.goals_by_category:  # OVON skips a child without goals in the scene
                goals += self.goals(child_key, where)
        return EpisodeSpec(
            episode_id=pooled_episode_id(scene_id, str(raw_id)),
            scene_id=scene_id,
            split=split,
            start_position=self.vector(episode["start_position"], 3, where, "start_position"),  # type: ignore[arg-type]
            start_rotation=rotation,  # type: ignore[arg-type]
            object_category=category,
            geodesic_distance=geodesic,
            goals=goals,
            children_object_categories=tuple(children),
        )


def read_scene_episodes(path: Path, split: str) -> list[EpisodeSpec]:
    """One scene file's episodes, resolved against its goals; any malformation is one line that
    names the file, the episode and the key."""
    path = Path(path)
    try:
        with gzip.open(path, "rt", encoding="utf-8") as handle:
            data = json.load(handle)
    except FileNotFoundError:
        raise EpisodeFileError(f"{path}: no such episode file") from None
    except (OSError, EOFError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise EpisodeFileError(f"{path}: not a gzip-compressed JSON file ({err})") from None
    if not isinstance(data, dict):
        raise EpisodeFileError(f"{path}: the file holds {type(data).__name__}, expected an object")
    missing = [key for key in ("episodes", "goals_by_category") if key not in data]
    if missing:
        raise EpisodeFileError(f"{path}: the file lacks key(s) {missing}")
    if not isinstance(data["goals_by_category"], dict) or not isinstance(data["episodes"], list):
        raise EpisodeFileError(f"{path}: 'episodes' must be a list and 'goals_by_category' an object")
    reader = _Reader(path, data)
    return [reader.episode(index, episode, split) for index, episode in enumerate(data["episodes"])]


def read_split(root: Path, split: str) -> list[EpisodeSpec]:
    """Every episode of a split, in a stable order (by scene file name, then file order)."""
    content = Path(root) / split / "content"
    files = sorted(content.glob("*.json.gz"))
    if not files:
        raise EpisodeFileError(f"{content}: no episode files (*.json.gz) for split '{split}'")
    first_file: dict[str, Path] = {}
    episodes = []
    for path in files:
        for episode in read_scene_episodes(path, split):
            if episode.episode_id in first_file:
                raise EpisodeFileError(
                    f"{path}: episode '{episode.episode_id}' of split '{split}' already appears in"
                    f" {first_file[episode.episode_id].name}; an episode is identified by its scene and its id"
                )
            first_file[episode.episode_id] = path
            episodes.append(episode)
    return episodes
