"""Reading and writing episode datasets in HM3D-OVON's layout (DESIGN.md §3).

A split lives in ``<root>/<split>/`` as one ``content/<scene>.json.gz`` per scene, each holding
``episodes`` and ``goals_by_category`` (keys ``<scene>_<category>``). Episodes name their goal
category; the goals (object ids, positions, view points) are looked up by that key, as OVON's
loader does. Files are written with a zero gzip timestamp so that equal datasets are equal
bytes.
"""

from __future__ import annotations

import gzip
import json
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
    path: Path, episodes: list[dict[str, Any]], goals_by_category: dict[str, list[dict[str, Any]]]
) -> None:
    """Write one scene's episodes and goals, atomically and byte-deterministically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = json.dumps({"episodes": episodes, "goals_by_category": goals_by_category}, sort_keys=True)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as handle:
        handle.write(payload.encode("utf-8"))
    tmp.replace(path)


def _require(mapping: Any, keys: tuple[str, ...], what: str, path: Path) -> None:
    if not isinstance(mapping, dict):
        raise EpisodeFileError(f"{path}: {what} is {type(mapping).__name__}, expected an object")
    missing = [key for key in keys if key not in mapping]
    if missing:
        raise EpisodeFileError(f"{path}: {what} lacks key(s) {missing}")


def _vector(value: Any, length: int, what: str, path: Path) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise EpisodeFileError(f"{path}: {what} is {value!r}, expected {length} numbers") from None
    if len(out) != length or not all(np.isfinite(out)):
        raise EpisodeFileError(f"{path}: {what} is {value!r}, expected {length} finite numbers")
    return out


def read_scene_episodes(path: Path, split: str) -> list[EpisodeSpec]:
    """One scene's episodes, resolved against its goals; any malformation names file and key."""
    path = Path(path)
    try:
        with gzip.open(path, "rt", encoding="utf-8") as handle:
            data = json.load(handle)
    except FileNotFoundError:
        raise EpisodeFileError(f"{path}: no such episode file") from None
    except (OSError, EOFError, json.JSONDecodeError) as err:
        raise EpisodeFileError(f"{path}: not a gzip-compressed JSON file ({err})") from None
    _require(data, ("episodes", "goals_by_category"), "the file", path)
    goals_by_category = data["goals_by_category"]
    if not isinstance(goals_by_category, dict):
        raise EpisodeFileError(f"{path}: goals_by_category is not an object")
    out = []
    for index, episode in enumerate(data["episodes"]):
        where = f"episode {index}"
        _require(episode, EPISODE_KEYS, where, path)
        _require(episode["info"], ("geodesic_distance",), f"{where}.info", path)
        key = f"{episode['scene_id']}_{episode['object_category']}"
        if key not in goals_by_category:
            raise EpisodeFileError(f"{path}: {where} names goals '{key}', absent from goals_by_category")
        goals = []
        for g, goal in enumerate(goals_by_category[key]):
            gwhere = f"goals_by_category['{key}'][{g}]"
            _require(goal, GOAL_KEYS, gwhere, path)
            views = []
            for v, view in enumerate(goal["view_points"]):
                _require(view, ("agent_state",), f"{gwhere}.view_points[{v}]", path)
                _require(view["agent_state"], ("position",), f"{gwhere}.view_points[{v}].agent_state", path)
                views.append(_vector(view["agent_state"]["position"], 3, f"{gwhere}.view_points[{v}]", path))
            if not views:
                raise EpisodeFileError(f"{path}: {gwhere} has no view points")
            goals.append(
                GoalInstance(
                    object_id=int(goal["object_id"]),
                    position=np.asarray(_vector(goal["position"], 3, f"{gwhere}.position", path)),
                    view_points=np.asarray(views, dtype=np.float64),
                )
            )
        if not goals:
            raise EpisodeFileError(f"{path}: {where} has no goal instances under '{key}'")
        out.append(
            EpisodeSpec(
                episode_id=str(episode["episode_id"]),
                scene_id=str(episode["scene_id"]),
                split=split,
                start_position=_vector(episode["start_position"], 3, f"{where}.start_position", path),  # type: ignore[arg-type]
                start_rotation=_vector(episode["start_rotation"], 4, f"{where}.start_rotation", path),  # type: ignore[arg-type]
                object_category=str(episode["object_category"]),
                geodesic_distance=float(episode["info"]["geodesic_distance"]),
                goals=goals,
            )
        )
    return out


def read_split(root: Path, split: str) -> list[EpisodeSpec]:
    """Every episode of a split, in a stable order (by scene file name, then file order)."""
    content = Path(root) / split / "content"
    files = sorted(content.glob("*.json.gz"))
    if not files:
        raise EpisodeFileError(f"{content}: no episode files (*.json.gz) for split '{split}'")
    episodes = [episode for path in files for episode in read_scene_episodes(path, split)]
    seen: set[str] = set()
    for episode in episodes:
        if episode.episode_id in seen:
            raise EpisodeFileError(f"{content}: episode_id '{episode.episode_id}' appears twice in split '{split}'")
        seen.add(episode.episode_id)
    return episodes
