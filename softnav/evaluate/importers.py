"""Other systems' per-episode results as this project's result lines, keeping their numbers.

MTU3D (`hm3d-online/ovon-nav.py` in ZorAttC/MTU3D) publishes one JSON object per run,
``{split: [{"scan_id", "episode_index", "sr", "spl", "object_category"}, ...]}``, where
``episode_index`` indexes the ``episodes`` list of the split's ``content/<name>.json.gz`` for the
scene ``scan_id`` (``00800-TEEsavR23oF``). An imported line is identified by split, scene and
index (``TEEsavR23oF:<index>``, the id this project's OVON loader gives that episode when the file
numbers its episodes from 0; with the episode files at hand the index is looked up instead).

MTU3D scores an episode differently from habitat-lab: success is the final geodesic distance to
a goal view point <= 0.25 m without the agent calling STOP, an episode whose goal is unreachable
from the start counts as a success with SPL 1, and the goals of `children_object_categories` are
not counted. Their `sr` and `spl` are kept as they are; each line says so in its `extra`, and
leaves null what MTU3D does not record (soft_spl, distances, path length, steps).
"""

from __future__ import annotations

import gzip
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from softnav.evaluate.results import ResultsFileError, append_result
from softnav.sim.episode_files import pooled_episode_id

MTU3D_SUCCESS_RULE = (
    "MTU3D: success = final geodesic distance to a goal view point <= 0.25 m, STOP not required; an episode"
    " whose goal is unreachable from the start counts as success with SPL 1; children categories not counted"
)
MTU3D_KEYS = ("scan_id", "episode_index", "sr", "spl", "object_category")


class ImportFileError(ValueError):
    """A file to import is not in the layout its system publishes."""


def _scene_name(scan_id: str) -> str:
    """HM3D's directory ``00800-TEEsavR23oF`` -> the scene's name ``TEEsavR23oF``."""
    return scan_id.split("-", 1)[1] if "-" in scan_id and scan_id.split("-", 1)[0].isdigit() else scan_id


def _episode_files(data_dir: Path, split: str, name: str, cache: dict[str, list[dict[str, Any]]]) -> list[dict]:
    if name not in cache:
        path = Path(data_dir) / split / "content" / f"{name}.json.gz"
        try:
            with gzip.open(path, "rt", encoding="utf-8") as handle:
                cache[name] = json.load(handle)["episodes"]
        except (OSError, EOFError, json.JSONDecodeError, KeyError, TypeError) as err:
            raise ImportFileError(f"{path}: cannot read the episodes that MTU3D's indices point into ({err})") from None
    return cache[name]


def mtu3d_lines(
    path: Path, splits: Sequence[str] | None = None, agent: str = "mtu3d", data_dir: Path | None = None
) -> list[dict[str, Any]]:
    """The result lines of an MTU3D results file (its `splits`, default all), in file order."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ImportFileError(f"{path}: no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ImportFileError(f"{path}: not a JSON file ({err})") from None
    if not isinstance(data, dict) or not any(isinstance(v, list) for v in data.values()):
        raise ImportFileError(f"{path}: expected MTU3D's layout, an object of split -> list of episode results")
    available = [k for k, v in data.items() if isinstance(v, list)]
    wanted = list(splits) if splits else available
    missing = [s for s in wanted if s not in available]
    if missing:
        raise ImportFileError(f"{path}: no split(s) {missing}; the file holds {available}")
    episodes_cache: dict[str, list[dict[str, Any]]] = {}
    lines = []
    for split in wanted:
        seen: dict[str, int] = {}
        for index, item in enumerate(data[split]):
            where = f"{path}: {split}[{index}]"
            if not isinstance(item, dict):
                raise ImportFileError(f"{where}: expected an object, got {type(item).__name__}")
            absent = [k for k in MTU3D_KEYS if k not in item]
            if absent:
                raise ImportFileError(f"{where}: lacks key(s) {absent}")
            scan_id, episode_index, category = item["scan_id"], item["episode_index"], item["object_category"]
            if not isinstance(scan_id, str) or not scan_id or not isinstance(category, str) or not category:
                raise ImportFileError(f"{where}: scan_id and object_category must be non-empty strings")
            if isinstance(episode_index, bool) or not isinstance(episode_index, int) or episode_index < 0:
                raise ImportFileError(f"{where}: episode_index is {episode_index!r}, expected an integer >= 0")
            sr, spl = item["sr"], item["spl"]
            if not (isinstance(sr, bool) or (isinstance(sr, (int, float)) and sr in (0, 1))):
                raise ImportFileError(f"{where}: sr is {sr!r}, expected true/false or 0/1")
            if isinstance(spl, bool) or not isinstance(spl, (int, float)) or not 0.0 <= spl <= 1.0:
                raise ImportFileError(f"{where}: spl is {spl!r}, expected a number in [0, 1]")
            name = _scene_name(scan_id)
            episode_id, scene_id, geodesic = f"{name}:{episode_index}", scan_id, None
            if data_dir is not None:
                episodes = _episode_files(data_dir, split, name, episodes_cache)
                if episode_index >= len(episodes):
                    raise ImportFileError(
                        f"{where}: episode_index {episode_index} is past the {len(episodes)} episodes of {name}"
                    )
                episode = episodes[episode_index]
                if episode.get("object_category") != category:
                    raise ImportFileError(
                        f"{where}: object_category {category!r}, but episode {episode_index} of {name} is"
                        f" {episode.get('object_category')!r}: the file was made from other episodes"
                    )
                episode_id = pooled_episode_id(str(episode["scene_id"]), str(episode["episode_id"]))
                scene_id, geodesic = str(episode["scene_id"]), (episode.get("info") or {}).get("geodesic_distance")
            if episode_id in seen:
                raise ImportFileError(f"{where}: episode {episode_id!r} already appears at {split}[{seen[episode_id]}]")
            seen[episode_id] = index
            lines.append(
                {
                    "episode_id": episode_id, "scene_id": scene_id, "split": split, "object_category": category,
                    "success": float(bool(sr)), "spl": float(spl), "soft_spl": None, "distance_to_goal": None,
                    "path_length": None, "geodesic_distance": geodesic, "steps": None, "decisions": None,
                    "agent": agent, "seed": None, "parse_failures": None, "rescues": None, "stop_called": None,
                    "extra": {
                        "source": "mtu3d", "source_file": path.name, "scan_id": scan_id,
                        "episode_index": episode_index, "success_rule": MTU3D_SUCCESS_RULE,
                    },
                }
            )  # fmt: skip
    return lines


def write_lines(out: Path, lines: list[dict[str, Any]]) -> None:
    """Write `lines` as a new results file, all or nothing (a killed import leaves no file)."""
    out = Path(out)
    if out.exists():
        raise ResultsFileError(
            f"{out} already exists; an import writes a new results file (remove it or pick another --out)"
        )
    tmp = out.with_name(f".{out.name}.importing")
    tmp.unlink(missing_ok=True)
    for line in lines:
        append_result(tmp, line)
    os.replace(tmp, out)
