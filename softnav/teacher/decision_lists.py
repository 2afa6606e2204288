"""Decision lists: the file format the scene encoder is trained from (no simulator needed).

A decision list is a directory:

    manifest.json          {"format": "softnav-decision-lists", "format_version": 1,
                            "features": <FeatureConfig as JSON>,
                            "shards": [{"name": "shard-000000", "n_decisions": 37,
                                        "episodes": ["ep-1", ...],
                                        "sha256": {"npz": "...", "json": "..."}}, ...]}
    shard-000000.npz       feature arrays of every decision in the shard (numpy, no pickle)
    shard-000000.json      {"format_version": 1, "decisions": [<metadata>, ...]}

Arrays in a shard are the per-entity tensors of `encoders.features.SceneFeatures`, padded per
entity (each object's points to `points_per_object`, each frontier's crop to `crop_size`^2) and
concatenated over decisions along the entity axis; `n_objects` / `n_frontiers` (one entry per
decision) say how many rows each decision owns. Keys: object_points (ΣNo, P, 6) float32,
object_point_mask (ΣNo, P) bool, object_box (ΣNo, 7) float32, object_positions (ΣNo, 3) float64,
object_ids (ΣNo,) int64, frontier_feats (ΣNf, 9) float32, frontier_crops (ΣNf, C, S, S) uint8,
frontier_positions (ΣNf, 3) float64, frontier_ids (ΣNf,) int64, n_objects, n_frontiers (n,) int64.

Per-decision metadata (JSON): episode_id, scene_id, step, instruction, category, strategy,
best_frontier (index into that decision's frontiers, -1 when none), target_object (index into its
objects, -1 when the right decision is a frontier), is_object_decision, object_categories (one
name per object, "" when unknown; a privileged label for the open-vocabulary head) and extra;
optionally episode_frame ({"origin": [x, y, z], "yaw": radians}: the frame the LM writes
coordinates in), absent from lists collected before it was recorded (`with_episode_frames`
fills it in from the episodes).

Writing is incremental and resumable: decisions are buffered per episode; `end_episode` marks an
episode complete, and complete episodes are written as a shard (temporary files, fsync, rename)
and only then listed in the manifest (itself replaced atomically). A shard not in the manifest
was cut by a kill: the writer deletes it on opening and its episodes count as not done.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from softnav._configbase import ConfigError, from_dict, to_dict
from softnav.encoders.config import FeatureConfig
from softnav.encoders.features import SceneFeatures
from softnav.geometry import EpisodeFrame
from softnav.persistence import MANIFEST, ShardWriter, check_json, check_shard_files, read_manifest, write_durable

FORMAT_NAME = "softnav-decision-lists"
FORMAT_VERSION = 1
_OBJECT_KEYS = ("object_points", "object_point_mask", "object_box", "object_positions", "object_ids")
_FRONTIER_KEYS = ("frontier_feats", "frontier_crops", "frontier_positions", "frontier_ids")
_ARRAY_KEYS = (*_OBJECT_KEYS, *_FRONTIER_KEYS, "n_objects", "n_frontiers")
_META_KEYS = (
    "episode_id", "scene_id", "step", "instruction", "category", "strategy", "best_frontier",
    "target_object", "is_object_decision", "object_categories", "extra",
)  # fmt: skip


class DecisionListError(ValueError):
    """A decision-list file is missing, malformed or of an unsupported version."""


@dataclass
class DecisionRecord:
    """One teacher decision with the entity features the agent had at that moment."""

    episode_id: str
    scene_id: str
    step: int
    instruction: str
    category: str
    strategy: str
    features: SceneFeatures
    best_frontier: int  # -1 when there is no frontier
    target_object: int  # -1 when the right decision is a frontier
    is_object_decision: bool
    object_categories: list[str]
    extra: dict[str, Any] = field(default_factory=dict)

    def validate(self) -> None:
        f = self.features
        if not -1 <= self.best_frontier < f.n_frontiers:
            raise ValueError(f"best_frontier {self.best_frontier} is outside the {f.n_frontiers} frontiers")
        if not -1 <= self.target_object < f.n_objects:
            raise ValueError(f"target_object {self.target_object} is outside the {f.n_objects} objects")
        if self.is_object_decision != (self.target_object >= 0):
            raise ValueError(
                f"is_object_decision={self.is_object_decision} disagrees with target_object={self.target_object}"
            )
        if len(self.object_categories) != f.n_objects:
            raise ValueError(f"{len(self.object_categories)} object_categories for {f.n_objects} objects")
        check_json("extra", self.extra)

    def metadata(self) -> dict[str, Any]:
        return {
            "episode_id": self.episode_id, "scene_id": self.scene_id, "step": int(self.step),
            "instruction": self.instruction, "category": self.category, "strategy": self.strategy,
            "best_frontier": int(self.best_frontier), "target_object": int(self.target_object),
            "is_object_decision": bool(self.is_object_decision),
            "object_categories": list(self.object_categories), "extra": self.extra,
        } | _frame_metadata(self.features.episode_frame)  # fmt: skip


def _frame_metadata(frame: EpisodeFrame | None) -> dict[str, Any]:
    if frame is None:
        return {}
    return {"episode_frame": {"origin": [float(v) for v in frame.origin], "yaw": float(frame.yaw)}}


def _frame_from_metadata(entry: dict[str, Any], where: str) -> EpisodeFrame | None:
    data = entry.get("episode_frame")
    if data is None:
        return None
    fields = data if isinstance(data, dict) else {}
    origin, yaw = fields.get("origin"), fields.get("yaw")
    if not (isinstance(origin, list) and len(origin) == 3 and all(isinstance(v, (int, float)) for v in origin)) or (
        not isinstance(yaw, (int, float))
    ):
        raise DecisionListError(f"{where}: episode_frame {data!r}: expected {{'origin': [x, y, z], 'yaw': radians}}")
    return EpisodeFrame((float(origin[0]), float(origin[1]), float(origin[2])), float(yaw))


def with_episode_frames(records: list[DecisionRecord], frames: dict[str, EpisodeFrame]) -> list[DecisionRecord]:
    """The records with each one's episode frame set from `frames` (by episode id) where it lacks one
    (lists collected before the frame was recorded); an episode missing from `frames` is an error."""
    missing = sorted({r.episode_id for r in records if r.features.episode_frame is None} - set(frames))
    if missing:
        raise ValueError(f"no episode frame for episode(s) {missing[:5]}{' ...' if len(missing) > 5 else ''}")
    return [
        r if r.features.episode_frame is not None
        else dataclasses.replace(r, features=dataclasses.replace(r.features, episode_frame=frames[r.episode_id]))
        for r in records
    ]  # fmt: skip


@dataclass
class DecisionLists:
    """Everything loaded from one decision-list directory."""

    records: list[DecisionRecord]
    features: FeatureConfig
    complete_episodes: list[str]


def _pack(records: list[DecisionRecord]) -> dict[str, np.ndarray]:
    arrays = {key: np.concatenate([getattr(r.features, key) for r in records]) for key in _OBJECT_KEYS + _FRONTIER_KEYS}
    arrays["n_objects"] = np.array([r.features.n_objects for r in records], np.int64)
    arrays["n_frontiers"] = np.array([r.features.n_frontiers for r in records], np.int64)
    return arrays


def _read_manifest(directory: Path) -> dict[str, Any]:
    return read_manifest(
        directory, format_name=FORMAT_NAME, format_version=FORMAT_VERSION, keys=("features",),
        shard_keys=("name", "n_decisions", "episodes", "sha256"), error=DecisionListError,
        what="a decision-list directory",
    )  # fmt: skip


class DecisionListWriter(ShardWriter[DecisionRecord]):
    """Appends decisions episode by episode; reopening the same directory resumes it."""

    records_key = "n_decisions"
    record_word = "decisions"

    def __init__(self, directory: str | Path, features: FeatureConfig, episodes_per_shard: int = 8) -> None:
        if episodes_per_shard <= 0:
            raise ValueError(f"episodes_per_shard must be positive, got {episodes_per_shard}")
        self.features = features
        path = Path(directory)
        manifest = None
        if (path / MANIFEST).exists():
            manifest = _read_manifest(path)
            if manifest["features"] != to_dict(features):
                raise DecisionListError(
                    f"{path / MANIFEST}: written with features {manifest['features']},"
                    f" this writer uses {to_dict(features)}"
                )
        new = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "features": to_dict(features), "shards": []}
        super().__init__(path, manifest, new, episodes_per_shard)

    def check(self, record: DecisionRecord) -> None:
        record.validate()
        crop = record.features.frontier_crops.shape[1:]
        expected = (self.features.crop_channels, self.features.crop_size, self.features.crop_size)
        if record.features.object_points.shape[1] != self.features.points_per_object or crop != expected:
            raise ValueError(f"record features were not made with this writer's FeatureConfig {self.features}")

    def add(self, record: DecisionRecord) -> None:
        self.add_record(record.episode_id, record)

    def write_shard(self, name: str, records: list[DecisionRecord]) -> dict[str, Path]:
        npz_path, json_path = self.directory / f"{name}.npz", self.directory / f"{name}.json"
        meta = {"format_version": FORMAT_VERSION, "decisions": [r.metadata() for r in records]}
        if records:
            arrays = _pack(records)
            write_durable(npz_path, lambda fh: np.savez(fh, **arrays))
        else:
            write_durable(npz_path, lambda fh: np.savez(fh))
        write_durable(json_path, json.dumps(meta).encode())
        return {"npz": npz_path, "json": json_path}

    def __enter__(self) -> DecisionListWriter:
        return self


def _load_shard(directory: Path, shard: dict[str, Any], features: FeatureConfig) -> list[DecisionRecord]:
    name = shard["name"]
    npz_path, json_path = directory / f"{name}.npz", directory / f"{name}.json"
    check_shard_files(directory, shard, {"npz": ".npz", "json": ".json"}, DecisionListError)
    try:
        meta = json.loads(json_path.read_text())
    except json.JSONDecodeError as err:
        raise DecisionListError(f"{json_path}: not valid JSON ({err})") from None
    if meta.get("format_version") != FORMAT_VERSION:
        raise DecisionListError(
            f"{json_path}: format_version {meta.get('format_version')!r}, expected {FORMAT_VERSION}"
        )
    if "decisions" not in meta:
        raise DecisionListError(f"{json_path}: missing key 'decisions'")
    decisions = meta["decisions"]
    if len(decisions) != shard["n_decisions"]:
        raise DecisionListError(f"{json_path}: {len(decisions)} decisions, manifest says {shard['n_decisions']}")
    if not decisions:
        return []
    try:
        with np.load(npz_path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except (ValueError, OSError) as err:
        raise DecisionListError(f"{npz_path}: unreadable ({err})") from None
    for key in _ARRAY_KEYS:
        if key not in arrays:
            raise DecisionListError(f"{npz_path}: missing array {key!r}")
    n_obj, n_fr = arrays["n_objects"], arrays["n_frontiers"]
    if len(n_obj) != len(decisions) or len(n_fr) != len(decisions):
        raise DecisionListError(f"{npz_path}: n_objects/n_frontiers do not have one entry per decision")
    for key in _OBJECT_KEYS + _FRONTIER_KEYS:
        total = int(n_obj.sum()) if key in _OBJECT_KEYS else int(n_fr.sum())
        if arrays[key].shape[0] != total:
            raise DecisionListError(f"{npz_path}: array {key!r} has {arrays[key].shape[0]} rows, expected {total}")
    crop_shape = (features.crop_channels, features.crop_size, features.crop_size)
    if arrays["object_points"].shape[1:] != (features.points_per_object, 6) or (
        arrays["frontier_crops"].shape[1:] != crop_shape
    ):
        raise DecisionListError(f"{npz_path}: array shapes disagree with the manifest's features {features}")
    o_off = np.concatenate([[0], np.cumsum(n_obj)])
    f_off = np.concatenate([[0], np.cumsum(n_fr)])
    records = []
    for i, entry in enumerate(decisions):
        missing = [key for key in _META_KEYS if key not in entry]
        if missing:
            raise DecisionListError(f"{json_path}: decisions[{i}] is missing key(s) {missing}")
        obj = {key: arrays[key][o_off[i] : o_off[i + 1]] for key in _OBJECT_KEYS}
        fr = {key: arrays[key][f_off[i] : f_off[i + 1]] for key in _FRONTIER_KEYS}
        frame = _frame_from_metadata(entry, f"{json_path}: decisions[{i}]")
        record = DecisionRecord(
            features=SceneFeatures(**obj, **fr, episode_frame=frame), **{k: entry[k] for k in _META_KEYS}
        )
        try:
            record.validate()
        except ValueError as err:
            raise DecisionListError(f"{json_path}: decisions[{i}]: {err}") from None
        records.append(record)
    return records


def load_decision_lists(directory: str | Path) -> DecisionLists:
    """All decisions listed in the manifest, in write order; any problem names the file and key."""
    directory = Path(directory)
    manifest = _read_manifest(directory)
    try:
        features = from_dict(FeatureConfig, manifest["features"], f"{directory / MANIFEST}: features")
    except ConfigError as err:
        raise DecisionListError(str(err)) from None
    records: list[DecisionRecord] = []
    episodes: list[str] = []
    for shard in manifest["shards"]:
        records.extend(_load_shard(directory, shard, features))
        episodes.extend(shard["episodes"])
    return DecisionLists(records, features, episodes)
