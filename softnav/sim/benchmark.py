"""The embedded benchmark on disk: generated on first use, reused after, resumable.

Layout of a data directory::

    MANIFEST.json                      generator version, seed, the config it was made from
    homes/<scene_id>.json              HomeSpec of every home (the mesh is rebuilt from it)
    <split>/content/<scene_id>.json.gz OVON-layout episodes and goals of each home

Homes and episodes depend only on the `homes` and `dataset` sections, the embodiment, the
vocabulary (its tables and looks, by digest) and the seed, so presets that differ only in sensor
resolution share a benchmark. Generation writes one home at a time and skips homes whose files
exist, so a killed run resumes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

from softnav._configbase import to_dict
from softnav.errors import SoftNavError
from softnav.sim.config import SimConfig
from softnav.sim.env import SceneFileError, build_scene
from softnav.sim.episode_files import content_path, write_scene_episodes
from softnav.sim.episodes import scene_episodes
from softnav.sim.homes import HomeSpec, generate_home
from softnav.sim.task import OBJECT_GOAL
from softnav.sim.vocabulary import SPLITS, goal_categories, vocabulary_digest
from softnav.types import EpisodeSpec

if TYPE_CHECKING:
    from softnav.config import Config

# 2: dense view points (no cap); 3: homes of more than 10 rooms, mounted objects within reach;
# 4: train homes hold the training-only names (the identity also carries the vocabulary's digest)
GENERATOR_VERSION = 4
EMBODIMENT_KEYS = ("camera_height", "agent_height", "agent_radius", "nav_cell")


class BenchmarkMismatchError(SoftNavError, RuntimeError):
    """A data directory holds a benchmark made from another configuration, or is not one."""


def _identity(cfg: Config) -> dict:
    sim: SimConfig = cfg.sim
    return {
        "generator_version": GENERATOR_VERSION,
        "seed": cfg.seed,
        "homes": to_dict(cfg.homes),
        "dataset": to_dict(cfg.dataset),
        "embodiment": {key: getattr(sim, key) for key in EMBODIMENT_KEYS},
        "vocabulary": vocabulary_digest(),  # new names or looks: a new benchmark, never mixed with the old
    }


def default_data_dir(cfg: Config) -> Path:
    digest = hashlib.sha256(json.dumps(_identity(cfg), sort_keys=True).encode()).hexdigest()[:8]
    return Path("data") / f"benchmark-seed{cfg.seed}-{digest}"


def scene_ids(cfg: Config, split: str) -> list[str]:
    count = cfg.dataset.homes.get(split, 0)
    prefix = {"train": "train", "val_seen": "seen", "val_seen_synonyms": "syn", "val_unseen": "unseen"}[split]
    return [f"{prefix}-{index:03d}" for index in range(count)]


def _home_seed(seed: int, split: str, index: int) -> int:
    return int(np.random.SeedSequence([seed, SPLITS.index(split), index]).generate_state(1)[0])


def is_released_dataset(data_dir: Path) -> bool:
    """Whether `data_dir` holds episodes made elsewhere (HM3D-OVON's ``<split>/content/*.json.gz``)
    rather than a benchmark this project generates: no manifest, no homes, some split's files."""
    data_dir = Path(data_dir)
    if (data_dir / "MANIFEST.json").exists() or (data_dir / "homes").exists():
        return False
    return any(any((data_dir / split / "content").glob("*.json.gz")) for split in SPLITS)


def open_manifest(path: Path, identity: dict[str, Any], mismatch: str, error: type[Exception]) -> bool:
    """Check a generated directory's manifest against the identity it must have and say whether
    its generation completed; with no manifest yet, write one marked incomplete (the generator
    then fills the directory and marks it complete). A manifest of another identity raises
    `error(mismatch)`."""
    if path.exists():
        try:
            stored = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise error(f"{path}: not valid JSON ({err}); expected the manifest `softnav generate` writes") from None
        if not isinstance(stored, dict):
            raise error(f"{path}: expected a JSON object, got {type(stored).__name__}")
        if stored.get("identity") != identity:
            raise error(mismatch)
        if stored.get("complete"):
            return True
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"identity": identity, "complete": False}, indent=2, sort_keys=True))
    return False


def ensure_benchmark(data_dir: Path, cfg: Config, progress: bool = True) -> Path:
    """Generate whatever part of the benchmark is missing; check the rest matches `cfg`. A
    released episode dataset (`is_released_dataset`) is used as it is."""
    data_dir = Path(data_dir)
    if is_released_dataset(data_dir):
        return data_dir
    manifest_path = data_dir / "MANIFEST.json"
    identity = _identity(cfg)
    if data_dir.exists() and not data_dir.is_dir():
        raise BenchmarkMismatchError(f"--data-dir {data_dir}: is a file; expected a benchmark directory or a new path")
    mismatch = (
        f"{data_dir} holds a benchmark made from another configuration (see {manifest_path});"
        " pass another --data-dir or delete that directory"
    )
    if open_manifest(manifest_path, identity, mismatch, BenchmarkMismatchError):
        return data_dir
    caster = dataclasses.replace(cfg.sim, renderer="embree")  # generation casts rays only; it draws no frame
    jobs = [(split, index, scene_id) for split in SPLITS for index, scene_id in enumerate(scene_ids(cfg, split))]
    homes_dir = data_dir / "homes"
    homes_dir.mkdir(exist_ok=True)
    for split, index, scene_id in tqdm(jobs, desc="generating homes", unit="home", disable=not progress):
        out = content_path(data_dir, split, scene_id)
        if out.exists():
            continue
        seed = _home_seed(cfg.seed, split, index)
        spec = generate_home(scene_id, split, seed, cfg.homes)
        (homes_dir / f"{scene_id}.json").write_text(spec.to_json())
        scene = build_scene(spec, caster)
        episodes, goals = scene_episodes(scene, split, goal_categories(split), cfg.sim, cfg.dataset, seed)
        write_scene_episodes(out, episodes, goals)
    manifest_path.write_text(json.dumps({"identity": identity, "complete": True}, indent=2, sort_keys=True))
    return data_dir


def load_episodes(data_dir: Path, split: str) -> list[EpisodeSpec]:
    return OBJECT_GOAL.episodes(Path(data_dir), split)


def load_home(data_dir: Path, scene_id: str) -> HomeSpec:
    path = Path(data_dir) / "homes" / f"{scene_id}.json"
    if not path.exists():
        raise FileNotFoundError(f"scene '{scene_id}': no home file at {path}")
    try:
        return HomeSpec.from_json(path.read_text())
    except (ValueError, UnicodeDecodeError) as err:
        raise SceneFileError(f"{path}: not a valid home file ({err})") from None
