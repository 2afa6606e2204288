"""The identity of an evaluation run: what its results file's header records and a resume checks.

A results line is only meaningful next to the run that wrote it, so a file's header holds the
agent, split and seed and digests of what the lines depend on: the checkpoint the agent read,
the benchmark split (episode files and homes), and the resolved config. Digests are of content,
not of paths or times, so the same run from another directory or machine matches.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from pathlib import Path
from typing import Any

from softnav._configbase import to_dict
from softnav.config import Config
from softnav.evaluate.agents import reads_encoder_only
from softnav.persistence import directory_digest, sha256_file
from softnav.sim.episode_files import content_path

# Settings that cannot change an episode's line: how many episodes and processes, what the
# reproduction distils, the preset's name (its values are in the digest), the seed (its own field),
# where the episodes run (a process pool and Ray write the same lines), how multi-goal episodes are
# generated (the benchmark digest covers the episode files they make), how an image-goal map is fitted,
# how SFT trains (a recipe change in a preset leaves every untrained agent's results resumable).
NOT_OUTCOME = (
    "preset",
    "seed",
    "reproduce",
    "eval.workers",
    "eval.episodes_per_split",
    "eval.geodesic_tolerance",
    "eval.backend",
    "eval.ray_address",
    "multigoal",
    "image_goal",  # how an image-goal map is fitted: the map itself is in the checkpoint's digest
    "eval.scene_encoder",  # a path: the encoder it names is in the checkpoint's digest
    "sft",  # how SFT trains: the weights it trained are in the checkpoint's digest, and evaluation reads no sft.*
)


def benchmark_digest(data_dir: str | os.PathLike[str], split: str, task: str = "ovon") -> str:
    """sha256 over a split's episode files and the homes they name: the episodes a run saw (a
    multi-goal task's episode files lie in `<data>/<task>/`, on the benchmark's homes)."""
    data_dir = Path(data_dir)
    episode_root = data_dir if task == "ovon" else data_dir / task
    digest = hashlib.sha256()
    if task != "ovon":
        digest.update(f"task\0{task}\n".encode())
    for episodes in sorted((episode_root / split / "content").glob("*.json.gz")):
        scene_id = episodes.name[: -len(".json.gz")]
        digest.update(f"{scene_id}\0{sha256_file(content_path(episode_root, split, scene_id))}\n".encode())
        home = data_dir / "homes" / f"{scene_id}.json"
        if home.is_file():
            digest.update(f"home\0{sha256_file(home)}\n".encode())
    return digest.hexdigest()[:16]


def config_digest(cfg: Config) -> str:
    """The resolved config's digest, leaving out what cannot change a line (NOT_OUTCOME)."""
    return cfg.digest(leave_out=NOT_OUTCOME)


def outcome_settings(cfg: Config, leave_out: tuple[str, ...] = ()) -> dict[str, Any]:
    """The resolved settings that can change a line (not NOT_OUTCOME, nor `leave_out`), flat as
    section.key: what two processes that share one run (a server and its client) must agree on."""
    flat: dict[str, Any] = {}
    for section in dataclasses.fields(cfg):
        values = to_dict(getattr(cfg, section.name))
        if not isinstance(values, dict):
            flat[section.name] = values
            continue
        for key, value in values.items():
            flat[f"{section.name}.{key}"] = value
    dropped = (*NOT_OUTCOME, *leave_out)
    return {name: value for name, value in flat.items() if name not in dropped and name.split(".", 1)[0] not in dropped}


def checkpoint_digest(agent: str, checkpoint: str | None, scene_encoder: str = "") -> str | None:
    """The digest of what the agent reads of its checkpoint: the encoder directory for the agents
    that read only the scene encoder (a `train encoder --out` dir also holds decision lists),
    else the whole directory, and with `scene_encoder` (`eval.scene_encoder`) the encoder read in
    place of the checkpoint's own; None for an agent without one."""
    if checkpoint is None:
        return None
    from softnav.policy.agents import resolve_encoder_dir

    path = Path(checkpoint)
    if reads_encoder_only(agent):
        path = resolve_encoder_dir(path)
    digest = directory_digest(path)
    if not scene_encoder:
        return digest
    swapped = directory_digest(resolve_encoder_dir(scene_encoder, "eval.scene_encoder"))
    return hashlib.sha256(f"{digest}\0scene_encoder\0{swapped}".encode()).hexdigest()[:16]


def run_identity(
    cfg: Config,
    agent: str,
    split: str,
    data_dir: Path,
    checkpoint: str | None,
    digests: dict[Any, str] | None = None,
    task: str = "ovon",
) -> dict[str, Any]:
    """The header identity (`results.IDENTITY_FIELDS`) of one agent on one split; `digests`
    caches the checkpoint and benchmark digests across the plans of one reproduction."""
    cache: dict[Any, Any] = {} if digests is None else digests
    swapped = cfg.eval.scene_encoder
    ckpt_key = (
        "checkpoint", reads_encoder_only(agent), str(Path(checkpoint).resolve()) if checkpoint else None,
        str(Path(swapped).resolve()) if swapped else None,
    )  # fmt: skip
    if ckpt_key not in cache:
        cache[ckpt_key] = checkpoint_digest(agent, checkpoint, swapped)
    bench_key = ("benchmark", str(Path(data_dir).resolve()), split, task)
    if bench_key not in cache:
        cache[bench_key] = benchmark_digest(data_dir, split, task)
    return {
        "agent": agent,
        "split": split,
        "seed": cfg.seed,
        "checkpoint": cache[ckpt_key],
        "benchmark": cache[bench_key],
        "config": config_digest(cfg),
    }
