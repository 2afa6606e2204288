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
import hashlib
import json
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from softnav._configbase import ConfigError, from_dict, to_dict
from softnav.encoders.config import FeatureConfig
from softnav.encoders.features import SceneFeatures
from softnav.geometry import EpisodeFrame

FORMAT_NAME = "softnav-decision-lists"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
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
        try:
            json.dumps(self.extra)
        except TypeError as err:
            raise ValueError(f"extra must be JSON-serialisable: {err}") from None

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


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _write_durable(path: Path, write: Any) -> None:
    """Write via a temporary file, fsync and rename, so `path` is either whole or absent."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        write(fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _pack(records: list[DecisionRecord]) -> dict[str, np.ndarray]:
    arrays = {key: np.concatenate([getattr(r.features, key) for r in records]) for key in _OBJECT_KEYS + _FRONTIER_KEYS}
    arrays["n_objects"] = np.array([r.features.n_objects for r in records], np.int64)
    arrays["n_frontiers"] = np.array([r.features.n_frontiers for r in records], np.int64)
    return arrays


def _read_manifest(directory: Path) -> dict[str, Any]:
    path = directory / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise DecisionListError(f"{path}: no manifest; {directory} is not a decision-list directory") from None
    except json.JSONDecodeError as err:
        raise DecisionListError(f"{path}: not valid JSON ({err})") from None
    for key in ("format", "format_version", "features", "shards"):
        if key not in manifest:
            raise DecisionListError(f"{path}: missing key {key!r}")
    if manifest["format"] != FORMAT_NAME:
        raise DecisionListError(f"{path}: format is {manifest['format']!r}, expected {FORMAT_NAME!r}")
    if manifest["format_version"] != FORMAT_VERSION:
        raise DecisionListError(
            f"{path}: format_version {manifest['format_version']!r} is not supported (this code reads {FORMAT_VERSION})"
        )
    for i, shard in enumerate(manifest["shards"]):
        for key in ("name", "n_decisions", "episodes", "sha256"):
            if key not in shard:
                raise DecisionListError(f"{path}: shards[{i}] is missing key {key!r}")
    return manifest


class DecisionListWriter:
    """Appends decisions episode by episode; reopening the same directory resumes it."""

    def __init__(self, directory: str | Path, features: FeatureConfig, episodes_per_shard: int = 8) -> None:
        if episodes_per_shard <= 0:
            raise ValueError(f"episodes_per_shard must be positive, got {episodes_per_shard}")
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.features = features
        self.episodes_per_shard = episodes_per_shard
        self.discarded: list[str] = []
        if (self.directory / MANIFEST).exists():
            self._manifest = _read_manifest(self.directory)
            if self._manifest["features"] != to_dict(features):
                raise DecisionListError(
                    f"{self.directory / MANIFEST}: written with features {self._manifest['features']},"
                    f" this writer uses {to_dict(features)}"
                )
        else:
            self._manifest = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "features": to_dict(features),
                              "shards": []}  # fmt: skip
            self._write_manifest()
        self._discard_strays()
        self._done = {e for shard in self._manifest["shards"] for e in shard["episodes"]}
        self._open: dict[str, list[DecisionRecord]] = {}
        self._ended: list[str] = []
        self._pending: list[DecisionRecord] = []

    def _discard_strays(self) -> None:
        listed = {shard["name"] for shard in self._manifest["shards"]}
        for path in sorted(self.directory.glob("shard-*")):
            stem = path.name.split(".")[0]
            if stem not in listed or path.name.endswith(".tmp"):
                self.discarded.append(path.name)
                path.unlink()
        for path in self.directory.glob(MANIFEST + ".tmp"):
            path.unlink()
        if self.discarded:
            warnings.warn(f"{self.directory}: discarded unlisted (cut) shard files {self.discarded}", stacklevel=3)

    def _write_manifest(self) -> None:
        text = json.dumps(self._manifest, indent=1).encode()
        _write_durable(self.directory / MANIFEST, lambda fh: fh.write(text))

    @property
    def completed_episodes(self) -> set[str]:
        """Episodes safely on disk (what a resumed collection may skip)."""
        return set(self._done)

    def is_complete(self, episode_id: str) -> bool:
        """On disk, or ended in this session and waiting for its shard."""
        return episode_id in self._done or episode_id in self._ended

    def add(self, record: DecisionRecord) -> None:
        if self.is_complete(record.episode_id):
            raise ValueError(f"episode {record.episode_id!r} is already complete; it cannot take more decisions")
        record.validate()
        crop = record.features.frontier_crops.shape[1:]
        expected = (self.features.crop_channels, self.features.crop_size, self.features.crop_size)
        if record.features.object_points.shape[1] != self.features.points_per_object or crop != expected:
            raise ValueError(f"record features were not made with this writer's FeatureConfig {self.features}")
        self._open.setdefault(record.episode_id, []).append(record)

    def end_episode(self, episode_id: str) -> None:
        """Mark an episode complete (it may have no decisions); shards are cut between episodes."""
        if self.is_complete(episode_id):
            raise ValueError(f"episode {episode_id!r} was already ended")
        self._pending.extend(self._open.pop(episode_id, []))
        self._ended.append(episode_id)
        if len(self._ended) >= self.episodes_per_shard:
            self.flush()

    def flush(self) -> None:
        """Write the ended episodes as one shard and list it in the manifest."""
        if not self._ended:
            return
        name = f"shard-{len(self._manifest['shards']):06d}"
        npz_path, json_path = self.directory / f"{name}.npz", self.directory / f"{name}.json"
        meta = {"format_version": FORMAT_VERSION, "decisions": [r.metadata() for r in self._pending]}
        if self._pending:
            arrays = _pack(self._pending)
            _write_durable(npz_path, lambda fh: np.savez(fh, **arrays))
        else:
            _write_durable(npz_path, lambda fh: np.savez(fh))
        text = json.dumps(meta).encode()
        _write_durable(json_path, lambda fh: fh.write(text))
        self._manifest["shards"].append(
            {"name": name, "n_decisions": len(self._pending), "episodes": list(self._ended),
             "sha256": {"npz": _sha256(npz_path), "json": _sha256(json_path)}}
        )  # fmt: skip
        self._write_manifest()
        self._done.update(self._ended)
        self._ended, self._pending = [], []

    def close(self) -> None:
        """Flush ended episodes; decisions of episodes never ended are dropped (they will be redone)."""
        self.flush()
        if self._open:
            warnings.warn(f"dropping decisions of unfinished episodes {sorted(self._open)}", stacklevel=2)
            self._open.clear()

    def __enter__(self) -> DecisionListWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _load_shard(directory: Path, shard: dict[str, Any], features: FeatureConfig) -> list[DecisionRecord]:
    name = shard["name"]
    npz_path, json_path = directory / f"{name}.npz", directory / f"{name}.json"
    for path, kind in ((npz_path, "npz"), (json_path, "json")):
        if not path.is_file():
            raise DecisionListError(f"{path}: listed in the manifest but missing")
        if _sha256(path) != shard["sha256"].get(kind):
            raise DecisionListError(f"{path}: checksum differs from the manifest (file damaged or edited)")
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
