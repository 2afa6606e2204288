"""SFT samples: what the SoftNav policy is fine-tuned from (one teacher decision per sample).

A sample directory::

    manifest.json            {"format": "softnav-sft-samples", "format_version": 1,
                              "dims": {"embedding": 256, "visual": 256 | null, "instruction": 384 | null},
                              "shards": [{"name": "shard-000000", "n_samples": 37, "episodes": ["ep-1", ...],
                                          "sha256": {"safetensors": "...", "json": "..."}}, ...]}
    shard-000000.safetensors arrays of every sample in the shard (safetensors, no pickle)
    shard-000000.json        {"format_version": 1, "samples": [<metadata>, ...]}

Arrays (samples concatenated along the first axis; the per-sample counts say who owns which rows):
``embeddings`` (ΣN, D) float32 — the frozen scene encoder's `SceneTokens` (frontiers first);
``kinds`` (ΣN,) int64 FRONTIER/OBJECT; ``positions`` (ΣN, 3) float64 world; ``entity_ids`` (ΣN,)
int64; ``scores`` (ΣN,) float32 (zeros where a sample has none); ``visual`` (ΣT, D_lm) float16 —
the visual-memory tokens at that step, already at the LM's width; ``instruction_embeddings``
(n_with, D_text) float32 — the text encoder's sentence embedding of the instruction, for samples
that carry one (the token selector conditions on it); ``n_entities``, ``n_visual`` (n,) int64.

Metadata per sample (JSON; floats round-trip exactly): episode_id, scene_id, step, category,
instruction, agent_position [x, y, z], agent_yaw, frame_origin [x, y, z], frame_yaw (the
`EpisodeFrame`), target_position [x, y, z] (the teacher's target, world), target_label (its
episode-frame coordinate as `format_coordinate` writes it: the SFT label), target_kind
(FRONTIER/OBJECT), target_index (the target's row among the sample's entities, -1 when it is
none of them), has_scores, has_visual, has_instruction_embedding, extra (free JSON).

Writing is incremental and resumable: samples are buffered per episode; `end_episode` marks an
episode complete, complete episodes are written as one shard (temporary file, fsync, rename) and
only then listed in the manifest (replaced atomically). Shard files not in the manifest were cut
by a kill: reopening the directory deletes them and their episodes count as not done. Loading
checks every shard's checksum, shapes and keys, and names the file and the key on any problem.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load_file, save

from softnav.geometry import EpisodeFrame, format_coordinate, parse_coordinate
from softnav.persistence import MANIFEST, ShardWriter, check_json, check_shard_files, read_manifest, write_durable
from softnav.types import FRONTIER, OBJECT, Pose, SceneTokens

FORMAT_NAME = "softnav-sft-samples"
FORMAT_VERSION = 1
_ENTITY_KEYS = ("embeddings", "kinds", "positions", "entity_ids", "scores")
_ARRAY_KEYS = (*_ENTITY_KEYS, "visual", "instruction_embeddings", "n_entities", "n_visual")
_META_KEYS = (
    "episode_id", "scene_id", "step", "category", "instruction", "agent_position", "agent_yaw",
    "frame_origin", "frame_yaw", "target_position", "target_label", "target_kind", "target_index",
    "has_scores", "has_visual", "has_instruction_embedding", "extra",
)  # fmt: skip


class SFTSampleError(ValueError):
    """An SFT sample file is missing, malformed or of an unsupported version."""


def target_label(frame: EpisodeFrame, target_position: np.ndarray) -> str:
    """The SFT label of a world target: its episode-frame coordinate as the LM writes it."""
    xy = frame.to_episode(np.asarray(target_position, dtype=np.float64))
    return format_coordinate(float(xy[0]), float(xy[1]))


@dataclass
class SFTSample:
    """One teacher decision as the policy sees it, with the teacher's answer."""

    episode_id: str
    scene_id: str
    step: int
    category: str
    instruction: str
    scene: SceneTokens  # embeddings (N, D) float32 array
    agent: Pose
    frame: EpisodeFrame
    target_position: np.ndarray  # (3,) world
    target_kind: int  # FRONTIER or OBJECT
    target_index: int  # row of the target in `scene`, -1 when it is no entity
    visual: np.ndarray | None = None  # (T, D_lm); stored float16
    instruction_embedding: np.ndarray | None = None  # (D_text,) float32
    target_label: str = ""  # filled from `frame` and `target_position` when left empty
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.target_position = np.asarray(self.target_position, dtype=np.float64).reshape(-1)
        if not self.target_label and self.target_position.shape == (3,):
            self.target_label = target_label(self.frame, self.target_position)

    @property
    def target_xy(self) -> tuple[float, float]:
        return parse_coordinate(self.target_label)

    def validate(self) -> None:
        """Raise ValueError naming the first field that is inconsistent."""
        for name in ("episode_id", "scene_id", "category", "instruction"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name).strip():
                raise ValueError(f"{name} is {getattr(self, name)!r}; expected a non-empty string")
        if self.target_position.shape != (3,) or not np.all(np.isfinite(self.target_position)):
            raise ValueError(f"target_position is {self.target_position}; expected 3 finite numbers")
        expected = target_label(self.frame, self.target_position)
        if self.target_label != expected:
            raise ValueError(f"target_label {self.target_label!r} disagrees with target_position ({expected!r})")
        if self.target_kind not in (FRONTIER, OBJECT):
            raise ValueError(f"target_kind is {self.target_kind!r}; expected {FRONTIER} (frontier) or {OBJECT}")
        emb = np.asarray(self.scene.embeddings)
        n = len(self.scene.kinds)
        if emb.ndim != 2:
            raise ValueError(f"scene embeddings have shape {emb.shape}; expected (N, D)")
        if not -1 <= self.target_index < n:
            raise ValueError(f"target_index {self.target_index} is outside the {n} entities")
        if self.target_index >= 0 and int(self.scene.kinds[self.target_index]) != self.target_kind:
            raise ValueError(
                f"target_index {self.target_index} is a kind-{int(self.scene.kinds[self.target_index])} entity"
                f" but target_kind is {self.target_kind}"
            )
        if self.scene.scores is not None and len(self.scene.scores) != n:
            raise ValueError(f"{len(self.scene.scores)} scores for {n} entities")
        if self.visual is not None and np.asarray(self.visual).ndim != 2:
            raise ValueError(f"visual has shape {np.asarray(self.visual).shape}; expected (T, D_lm)")
        if self.instruction_embedding is not None and np.asarray(self.instruction_embedding).ndim != 1:
            shape = np.asarray(self.instruction_embedding).shape
            raise ValueError(f"instruction_embedding has shape {shape}; expected (D,)")
        for value, name in ((self.agent.yaw, "agent yaw"), (self.frame.yaw, "frame yaw")):
            if not math.isfinite(value):
                raise ValueError(f"{name} is {value}; expected a finite angle in radians")
        check_json("extra", self.extra)

    def metadata(self) -> dict[str, Any]:
        return {
            "episode_id": self.episode_id, "scene_id": self.scene_id, "step": int(self.step),
            "category": self.category, "instruction": self.instruction,
            "agent_position": [float(v) for v in self.agent.position], "agent_yaw": float(self.agent.yaw),
            "frame_origin": [float(v) for v in self.frame.origin], "frame_yaw": float(self.frame.yaw),
            "target_position": [float(v) for v in self.target_position], "target_label": self.target_label,
            "target_kind": int(self.target_kind), "target_index": int(self.target_index),
            "has_scores": self.scene.scores is not None, "has_visual": self.visual is not None,
            "has_instruction_embedding": self.instruction_embedding is not None, "extra": self.extra,
        }  # fmt: skip

    def dims(self) -> dict[str, int | None]:
        return {
            "embedding": int(np.asarray(self.scene.embeddings).shape[1]),
            "visual": None if self.visual is None else int(np.asarray(self.visual).shape[1]),
            "instruction": None if self.instruction_embedding is None else len(self.instruction_embedding),
        }


def _pack(samples: list[SFTSample], dims: dict[str, int | None]) -> dict[str, np.ndarray]:
    d_emb, d_vis, d_ins = dims["embedding"] or 0, dims["visual"] or 0, dims["instruction"] or 0
    emb = [np.asarray(s.scene.embeddings, dtype=np.float32).reshape(-1, d_emb) for s in samples]
    vis = [np.asarray(s.visual, dtype=np.float16) for s in samples if s.visual is not None]
    ins = [
        np.asarray(s.instruction_embedding, np.float32)[None] for s in samples if s.instruction_embedding is not None
    ]
    scores = [
        np.zeros(len(s.scene.kinds), np.float32) if s.scene.scores is None else np.asarray(s.scene.scores, np.float32)
        for s in samples
    ]

    def cat(parts: list[np.ndarray], empty: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(np.concatenate(parts)) if parts else empty

    return {
        "embeddings": cat(emb, np.zeros((0, d_emb), np.float32)),
        "kinds": cat([np.asarray(s.scene.kinds, np.int64) for s in samples], np.zeros(0, np.int64)),
        "positions": cat([np.asarray(s.scene.positions, np.float64).reshape(-1, 3) for s in samples], np.zeros((0, 3))),
        "entity_ids": cat([np.asarray(s.scene.entity_ids, np.int64) for s in samples], np.zeros(0, np.int64)),
        "scores": cat(scores, np.zeros(0, np.float32)),
        "visual": cat(vis, np.zeros((0, d_vis), np.float16)),
        "instruction_embeddings": cat(ins, np.zeros((0, d_ins), np.float32)),
        "n_entities": np.array([len(s.scene.kinds) for s in samples], np.int64),
        "n_visual": np.array([0 if s.visual is None else len(s.visual) for s in samples], np.int64),
    }


def _read_manifest(directory: Path) -> dict[str, Any]:
    path = directory / MANIFEST
    manifest = read_manifest(
        directory, format_name=FORMAT_NAME, format_version=FORMAT_VERSION, keys=("dims",),
        shard_keys=("name", "n_samples", "episodes", "sha256"), error=SFTSampleError,
        what="an SFT sample directory",
    )  # fmt: skip
    dims = manifest["dims"]
    if not isinstance(dims, dict) or set(dims) != {"embedding", "visual", "instruction"}:
        raise SFTSampleError(f"{path}: key 'dims' must map 'embedding', 'visual', 'instruction' to widths or null")
    return manifest


class SFTSampleWriter(ShardWriter[SFTSample]):
    """Appends samples episode by episode; reopening the same directory resumes it."""

    records_key = "n_samples"
    record_word = "samples"

    def __init__(
        self, directory: str | Path, episodes_per_shard: int = 8, provenance: dict[str, Any] | None = None
    ) -> None:
        """`provenance`: what the samples were collected with (teacher, encoder, split). A new
        directory records it; resuming one that recorded another is refused, so that two teachers'
        or two encoders' samples never mix in one pool. A directory written before provenance was
        recorded is resumed unchecked, as before."""
        if episodes_per_shard <= 0:
            raise ValueError(f"episodes_per_shard must be positive, got {episodes_per_shard}")
        path = Path(directory)
        manifest = _read_manifest(path) if (path / MANIFEST).exists() else None
        new = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION,
               "dims": {"embedding": None, "visual": None, "instruction": None}, "shards": []}  # fmt: skip
        super().__init__(path, manifest, new, episodes_per_shard)
        self._dims: dict[str, int | None] = dict(self._manifest["dims"])
        if provenance is not None:
            self._adopt_provenance(json.loads(json.dumps(provenance)))  # as the manifest will hold it

    def _adopt_provenance(self, provenance: dict[str, Any]) -> None:
        stored = self._manifest.get("provenance")
        if stored is None:
            if not self._manifest["shards"]:
                self._manifest["provenance"] = provenance
            return
        differ = sorted(key for key in stored.keys() | provenance.keys() if stored.get(key) != provenance.get(key))
        if differ:
            said = "; ".join(f"{key}: {stored.get(key)!r} there, {provenance.get(key)!r} now" for key in differ)
            raise ValueError(
                f"{self.directory}: its samples were collected otherwise ({said}); collect into another directory"
            )

    def check(self, sample: SFTSample) -> None:
        sample.validate()
        for key, width in sample.dims().items():
            if width is None:
                continue
            if self._dims[key] is None:
                self._dims[key] = width
            elif self._dims[key] != width:
                raise ValueError(f"sample {key} width {width} differs from this directory's {self._dims[key]}")

    def add(self, sample: SFTSample) -> None:
        self.add_record(sample.episode_id, sample)

    def write_shard(self, name: str, records: list[SFTSample]) -> dict[str, Path]:
        st_path, json_path = self.directory / f"{name}.safetensors", self.directory / f"{name}.json"
        write_durable(st_path, save(_pack(records, self._dims), metadata={"format": FORMAT_NAME}))
        meta = {"format_version": FORMAT_VERSION, "samples": [s.metadata() for s in records]}
        write_durable(json_path, json.dumps(meta).encode())
        self._manifest["dims"] = dict(self._dims)
        return {"safetensors": st_path, "json": json_path}

    def __enter__(self) -> SFTSampleWriter:
        return self


def _check_arrays(path: Path, arrays: dict[str, np.ndarray], n: int, dims: dict[str, Any]) -> None:
    for key in _ARRAY_KEYS:
        if key not in arrays:
            raise SFTSampleError(f"{path}: missing array {key!r}")
    for key in ("n_entities", "n_visual"):
        if arrays[key].shape != (n,):
            raise SFTSampleError(f"{path}: array {key!r} has shape {arrays[key].shape}, expected ({n},)")
    total = int(arrays["n_entities"].sum())
    for key in _ENTITY_KEYS:
        if arrays[key].shape[:1] != (total,):
            raise SFTSampleError(f"{path}: array {key!r} has {arrays[key].shape[0]} rows, expected {total}")
    if arrays["visual"].shape[0] != int(arrays["n_visual"].sum()):
        raise SFTSampleError(f"{path}: array 'visual' has {arrays['visual'].shape[0]} rows, n_visual says otherwise")
    widths = {"embeddings": "embedding", "visual": "visual", "instruction_embeddings": "instruction"}
    for key, dim in widths.items():
        array = arrays[key]
        if array.shape[0] and (array.ndim != 2 or array.shape[1] != dims[dim]):
            raise SFTSampleError(f"{path}: array {key!r} has shape {array.shape}, manifest dims say width {dims[dim]}")
    if arrays["positions"].ndim != 2 or arrays["positions"].shape[1] != 3:
        raise SFTSampleError(f"{path}: array 'positions' has shape {arrays['positions'].shape}, expected (N, 3)")


def _vector(entry: dict[str, Any], key: str, where: str) -> tuple[float, float, float]:
    value = entry[key]
    if not isinstance(value, list) or len(value) != 3 or not all(isinstance(v, (int, float)) for v in value):
        raise SFTSampleError(f"{where}: key {key!r} is {value!r}; expected [x, y, z]")
    return (float(value[0]), float(value[1]), float(value[2]))


def _load_shard(directory: Path, shard: dict[str, Any], dims: dict[str, Any]) -> list[SFTSample]:
    name = shard["name"]
    st_path, json_path = directory / f"{name}.safetensors", directory / f"{name}.json"
    check_shard_files(directory, shard, {"safetensors": ".safetensors", "json": ".json"}, SFTSampleError)
    try:
        meta = json.loads(json_path.read_text())
    except json.JSONDecodeError as err:
        raise SFTSampleError(f"{json_path}: not valid JSON ({err})") from None
    if not isinstance(meta, dict) or meta.get("format_version") != FORMAT_VERSION:
        raise SFTSampleError(f"{json_path}: key 'format_version' is not {FORMAT_VERSION}")
    if "samples" not in meta:
        raise SFTSampleError(f"{json_path}: missing key 'samples'")
    entries = meta["samples"]
    if len(entries) != shard["n_samples"]:
        raise SFTSampleError(f"{json_path}: {len(entries)} samples, manifest says {shard['n_samples']}")
    try:
        arrays = load_file(str(st_path))
    except (SafetensorError, OSError, ValueError) as err:
        raise SFTSampleError(f"{st_path}: unreadable ({err})") from None
    _check_arrays(st_path, arrays, len(entries), dims)
    e_off = np.concatenate([[0], np.cumsum(arrays["n_entities"])])
    v_off = np.concatenate([[0], np.cumsum(arrays["n_visual"])])
    i_row = 0
    samples = []
    for i, entry in enumerate(entries):
        where = f"{json_path}: samples[{i}]"
        missing = [key for key in _META_KEYS if key not in entry]
        if missing:
            raise SFTSampleError(f"{where} is missing key(s) {missing}")
        rows = slice(int(e_off[i]), int(e_off[i + 1]))
        if entry["has_visual"] != bool(arrays["n_visual"][i]):
            raise SFTSampleError(f"{where}: key 'has_visual' disagrees with n_visual {int(arrays['n_visual'][i])}")
        visual = arrays["visual"][int(v_off[i]) : int(v_off[i + 1])] if entry["has_visual"] else None
        instruction_embedding = None
        if entry["has_instruction_embedding"]:
            if i_row >= arrays["instruction_embeddings"].shape[0]:
                raise SFTSampleError(f"{where}: key 'has_instruction_embedding' but the shard has too few rows")
            instruction_embedding = arrays["instruction_embeddings"][i_row]
            i_row += 1
        try:
            scene = SceneTokens(
                embeddings=arrays["embeddings"][rows],
                kinds=arrays["kinds"][rows],
                positions=arrays["positions"][rows],
                entity_ids=arrays["entity_ids"][rows],
                scores=arrays["scores"][rows] if entry["has_scores"] else None,
            )
            sample = SFTSample(
                episode_id=entry["episode_id"], scene_id=entry["scene_id"], step=int(entry["step"]),
                category=entry["category"], instruction=entry["instruction"], scene=scene,
                agent=Pose(_vector(entry, "agent_position", where), float(entry["agent_yaw"])),
                frame=EpisodeFrame(_vector(entry, "frame_origin", where), float(entry["frame_yaw"])),
                target_position=np.asarray(_vector(entry, "target_position", where)),
                target_kind=int(entry["target_kind"]), target_index=int(entry["target_index"]),
                visual=visual, instruction_embedding=instruction_embedding,
                target_label=str(entry["target_label"]), extra=entry["extra"],
            )  # fmt: skip
            sample.validate()
        except (TypeError, ValueError) as err:
            if isinstance(err, SFTSampleError):
                raise
            raise SFTSampleError(f"{where}: {err}") from None
        samples.append(sample)
    if i_row != arrays["instruction_embeddings"].shape[0]:
        raise SFTSampleError(f"{st_path}: array 'instruction_embeddings' has rows no sample claims")
    return samples


def load_sft_samples(directory: str | Path) -> list[SFTSample]:
    """All samples listed in the manifest, home by home and episode by episode (`episode_order`),
    each episode's decisions in the order they were made; any problem names the file and key.

    Not in write order: a collection under a cap plays its homes in rounds, and one extended with
    more episodes appends them at the end, yet a study's training subset and SFT's batches should
    depend only on which episodes a pool holds."""
    directory = Path(directory)
    manifest = _read_manifest(directory)
    samples: list[SFTSample] = []
    for shard in manifest["shards"]:
        samples.extend(_load_shard(directory, shard, manifest["dims"]))
    return sorted(samples, key=lambda s: episode_order(s.scene_id, s.episode_id))  # stable: decisions keep theirs


def episode_order(scene_id: str, episode_id: str) -> tuple[str, tuple[str | int, ...]]:
    """Sort key of an episode: its home, then its id with digit runs read as numbers (`"9"` before
    `"10"`, as released datasets number their episodes)."""
    parts = re.split(r"(\d+)", episode_id)  # text at even positions, digits at odd ones: always comparable
    return scene_id, tuple(int(t) if i % 2 else t for i, t in enumerate(parts))


def completed_episodes(directory: str | Path) -> list[str]:
    """Episodes whose samples are safely on disk, in write order (without opening the shards)."""
    return [e for shard in _read_manifest(Path(directory))["shards"] for e in shard["episodes"]]
