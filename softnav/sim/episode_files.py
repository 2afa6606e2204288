"""Reading and writing episode datasets in HM3D-OVON's layout, as OVON releases them (docs/architecture.md §4).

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
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from softnav.errors import SoftNavError
from softnav.types import GOAL_TYPES, EpisodeSpec, GoalInstance, ImageGoal, SubTask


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

    def start_rotation(self, episode: dict[str, Any], where: str) -> tuple[float, ...]:
        """The start quaternion [x, y, z, w], which must turn about +y only (Habitat's agents do)."""
        rotation = self.vector(episode["start_rotation"], 4, where, "start_rotation")
        if abs(rotation[0]) > 1e-6 or abs(rotation[2]) > 1e-6:
            raise self.fail(where, f"start_rotation {list(rotation)} is not a rotation about +y ([0, s, 0, c])")
        return rotation

    def child_goals(self, scene_id: str, children: list[str], where: str) -> list[GoalInstance]:
        """The goals of a category's children in this scene, as OVON counts them: a child without
        goals in the scene is skipped."""
        goals: list[GoalInstance] = []
        for child in children:
            child_key = goals_key(scene_id, child)
            if child_key in self.goals_by_category:
                goals += self.goals(child_key, where)
        return goals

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
        rotation = self.start_rotation(episode, where)
        key = goals_key(scene_id, category)
        if key not in self.goals_by_category:
            raise self.fail(
                where, f"object_category '{category}' has no goals: key '{key}' is absent from goals_by_category"
            )
        goals = list(self.goals(key, where))
        children = episode.get("children_object_categories") or []
        if not isinstance(children, list) or not all(isinstance(c, str) for c in children):
            raise self.fail(where, f"children_object_categories is {children!r}, expected a list of names")
        goals += self.child_goals(scene_id, children, where)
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
    data = _load_episode_file(path)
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
    return _read_split_files(Path(root), split, read_scene_episodes)


def _load_episode_file(path: Path) -> Any:
    """The JSON of one gzip-compressed episode file; a missing or undecodable file is one line."""
    try:
        with gzip.open(path, "rt", encoding="utf-8") as handle:
            return json.load(handle)
    except FileNotFoundError:
        raise EpisodeFileError(f"{path}: no such episode file") from None
    except (OSError, EOFError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise EpisodeFileError(f"{path}: not a gzip-compressed JSON file ({err})") from None


def _read_split_files(root: Path, split: str, read_file: Callable[[Path, str], list[EpisodeSpec]]) -> list[EpisodeSpec]:
    """Every episode of a split's content files, read by `read_file`, with duplicate ids refused."""
    content = root / split / "content"
    files = sorted(content.glob("*.json.gz"))
    if not files:
        raise EpisodeFileError(f"{content}: no episode files (*.json.gz) for split '{split}'")
    first_file: dict[str, Path] = {}
    episodes = []
    for path in files:
        for episode in read_file(path, split):
            if episode.episode_id in first_file:
                raise EpisodeFileError(
                    f"{path}: episode '{episode.episode_id}' of split '{split}' already appears in"
                    f" {first_file[episode.episode_id].name}; an episode is identified by its scene and its id"
                )
            first_file[episode.episode_id] = path
            episodes.append(episode)
    return episodes


# -- multi-goal episodes: GOAT-Bench's layout, and SG3D's navigation form as MTU3D runs it ---------

TASK_EPISODE_KEYS = ("episode_id", "scene_id", "start_position", "start_rotation", "tasks")


def write_task_episodes(path: Path, episodes: list[dict[str, Any]], goals: dict[str, list[dict[str, Any]]]) -> None:
    """Write one scene's multi-goal episodes and `goals` (GOAT's key), atomically and byte-deterministically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = json.dumps({"episodes": episodes, "goals": goals}, sort_keys=True)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as handle:
        handle.write(payload.encode("utf-8"))
    tmp.replace(path)


class _TaskReader(_Reader):
    """One GOAT or SG3D scene file. As GOAT-Bench's loader: a task's goals are found by category
    (the key ``<scene>_<category>``, else the entry whose instances are of that category); an object
    goal counts every instance of the category and of its children's categories, a description or
    image goal the one instance its `object_id` names. A task's fourth element is an image index
    (GOAT) or a step sentence (SG3D)."""

    def category_key(self, scene_id: str, category: str, where: str) -> str:
        key = goals_key(scene_id, category)
        if key in self.goals_by_category:
            return key
        for other, entries in self.goals_by_category.items():  # GOAT's loader matches by category
            first = entries[0] if isinstance(entries, list) and entries else None
            if isinstance(first, dict) and first.get("object_category") == category:
                return other
        raise self.fail(where, f"category '{category}' has no goals: key '{key}' is absent from goals")

    def image_goal(self, raw: Any, where: str) -> ImageGoal:
        keys = ("position", "rotation", "hfov", "image_dimensions", "frame_coverage", "object_coverage")
        self.require(raw, keys, where, "the image goal")
        dims = self.vector(raw["image_dimensions"], 2, where, "image_dimensions")
        return ImageGoal(
            position=self.vector(raw["position"], 3, where, "image goal position"),  # type: ignore[arg-type]
            rotation=self.vector(raw["rotation"], 4, where, "image goal rotation"),  # type: ignore[arg-type]
            hfov=self.vector([raw["hfov"]], 1, where, "hfov")[0],
            image_dimensions=(int(dims[0]), int(dims[1])),
            frame_coverage=self.vector([raw["frame_coverage"]], 1, where, "frame_coverage")[0],
            object_coverage=self.vector([raw["object_coverage"]], 1, where, "object_coverage")[0],
        )

    def subtask(self, scene_id: str, task: Any, where: str) -> SubTask:
        if not isinstance(task, list) or len(task) not in (3, 4):
            raise self.fail(where, f"{task!r}: expected [category, goal_type, object_id(, image index or sentence)]")
        category, goal_type, object_id = task[0], task[1], task[2]
        if not isinstance(category, str) or not category:
            raise self.fail(where, f"category {category!r}: expected a non-empty string")
        if goal_type not in GOAL_TYPES:
            raise self.fail(where, f"goal type {goal_type!r}: expected one of {', '.join(GOAL_TYPES)}")
        key = self.category_key(scene_id, category, where)
        goals = list(self.goals(key, where))
        entries = self.goals_by_category[key]
        if goal_type == "object":
            goals += self.child_goals(scene_id, entries[0].get("children_object_categories") or [], where)
            return SubTask("object", category, None, category, goals)
        matches = [g for g, entry in enumerate(entries) if entry.get("object_id") == object_id]
        if len(matches) != 1:
            raise self.fail(where, f"object_id {object_id!r}: {len(matches)} instances of '{key}' carry it, expected 1")
        entry, instance = entries[matches[0]], goals[matches[0]]
        extra = task[3] if len(task) == 4 else None
        image = None
        if goal_type == "image":
            images = entry.get("image_goals") or []
            if isinstance(extra, bool) or not isinstance(extra, int) or not 0 <= extra < len(images):
                raise self.fail(where, f"image index {extra!r}: '{object_id}' has {len(images)} image goals")
            image = self.image_goal(images[extra], f"{where}, image goal {extra}")
            text = category
        elif isinstance(extra, str) and extra:
            text = extra  # an SG3D step sentence
        else:
            text = entry.get("lang_desc")
            if not isinstance(text, str) or not text:
                raise self.fail(where, f"description goal '{object_id}' has no lang_desc")
        return SubTask(goal_type, category, str(object_id), text, [instance], image)

    def task_episode(self, index: int, episode: Any, split: str) -> EpisodeSpec:
        where = f"episode {index}"
        self.require(episode, TASK_EPISODE_KEYS, where, "the episode")
        raw_id = episode["episode_id"]
        if isinstance(raw_id, bool) or not isinstance(raw_id, (str, int)) or raw_id == "":
            raise self.fail(where, f"episode_id is {raw_id!r}, expected a non-empty string or an integer")
        where = f"episode {index} (episode_id {str(raw_id)!r})"
        scene_id = episode["scene_id"]
        if not isinstance(scene_id, str) or not scene_id:
            raise self.fail(where, f"scene_id is {scene_id!r}, expected a non-empty string")
        tasks = episode["tasks"]
        if not isinstance(tasks, list) or not tasks:
            raise self.fail(where, "tasks is empty: a multi-goal episode has at least one sub-task")
        subtasks = tuple(self.subtask(scene_id, task, f"{where}, task {t}") for t, task in enumerate(tasks))
        rotation = self.start_rotation(episode, where)
        info = episode.get("info") or {}
        geodesic = float("nan")
        if isinstance(info, dict) and "geodesic_distance" in info:
            geodesic = self.vector([info["geodesic_distance"]], 1, where, "info.geodesic_distance")[0]
        return EpisodeSpec(
            episode_id=pooled_episode_id(scene_id, str(raw_id)),
            scene_id=scene_id,
            split=split,
            start_position=self.vector(episode["start_position"], 3, where, "start_position"),  # type: ignore[arg-type]
            start_rotation=rotation,  # type: ignore[arg-type]
            object_category=subtasks[0].category,
            geodesic_distance=geodesic,
            goals=subtasks[0].goals,
            subtasks=subtasks,
        )


def read_task_scene_episodes(path: Path, split: str) -> list[EpisodeSpec]:
    """One GOAT or SG3D scene file's episodes (`goals`, or `goals_by_category` as MTU3D renames it)."""
    path = Path(path)
    data = _load_episode_file(path)
    if not isinstance(data, dict) or "episodes" not in data or not ({"goals", "goals_by_category"} & set(data)):
        raise EpisodeFileError(f"{path}: expected an object with 'episodes' and 'goals'")
    goals = data.get("goals", data.get("goals_by_category"))
    if not isinstance(goals, dict) or not isinstance(data["episodes"], list):
        raise EpisodeFileError(f"{path}: 'episodes' must be a list and 'goals' an object")
    reader = _TaskReader(path, {"goals_by_category": goals})
    return [reader.task_episode(index, episode, split) for index, episode in enumerate(data["episodes"])]


def read_task_split(root: Path, split: str) -> list[EpisodeSpec]:
    """Every multi-goal episode of a split, in a stable order (by scene file name, then file order)."""
    return _read_split_files(Path(root), split, read_task_scene_episodes)


@dataclass(frozen=True)
class StoredImageGoal:
    """One image goal as a GOAT scene file stores it, with the instance it shows."""

    scene_id: str
    category: str
    object_id: str
    index: int  # its place in the instance's `image_goals`
    goal: ImageGoal


def read_image_goals(path: Path) -> list[StoredImageGoal]:
    """Every image goal of every goal instance a GOAT scene file stores, whether or not one of its
    episodes asks for it: what a map from goal images to the goal's name is fitted on."""
    path = Path(path)
    data = _load_episode_file(path)
    goals = data.get("goals", data.get("goals_by_category")) if isinstance(data, dict) else None
    if not isinstance(goals, dict):
        raise EpisodeFileError(f"{path}: expected an object with 'goals' (a GOAT scene file)")
    scene_id = path.name[: -len(".json.gz")] if path.name.endswith(".json.gz") else path.stem
    reader = _TaskReader(path, {"goals_by_category": goals})
    out = []
    for key, entries in sorted(goals.items()):
        for g, entry in enumerate(entries if isinstance(entries, list) else []):
            where = f"goals['{key}'][{g}]"
            reader.require(entry, ("object_category", "object_id"), where, "the goal")
            for i, raw in enumerate(entry.get("image_goals") or []):
                image = reader.image_goal(raw, f"{where}, image goal {i}")
                out.append(StoredImageGoal(scene_id, str(entry["object_category"]), str(entry["object_id"]), i, image))
    return out


def read_split_image_goals(root: Path, split: str) -> list[StoredImageGoal]:
    """Every stored image goal of a GOAT split, by scene file name, then file order."""
    files = sorted((Path(root) / split / "content").glob("*.json.gz"))
    if not files:
        raise EpisodeFileError(f"{Path(root) / split / 'content'}: no scene files (generate the task first)")
    return [goal for path in files for goal in read_image_goals(path)]
