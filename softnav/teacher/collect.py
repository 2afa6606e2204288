"""Collect decision lists: the privileged teacher explores, every decision is recorded.

Privileged (it reads the simulator, and says so): the teacher picks targets by geodesic distance
and each bank object's category is looked up by its instance id in the home's spec. The
features, though, are the agent's own: its frontiers and object bank through `view_features`,
exactly what the 3d-policy agent encodes at test time.

Episodes run through the one decision loop (`run_decision_agent`), teacher strategies
best / closest / mixed in turn (round-robin over the chosen episodes). Writing is resumable:
one shard per episode by default, so a kill loses at most the episodes in flight, and a rerun
skips complete ones. With `workers > 1`, episodes run in spawned processes (one torch and one
ray-casting thread each) and are written in the fixed episode order, so the files do not
depend on the number of workers.

Decision lists on validation homes exist only to measure zero-shot grounding; never train on them.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import random
from collections.abc import Callable, Iterator
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from softnav.config import Config
from softnav.encoders.config import FeatureConfig
from softnav.policy.baselines import stable_hash
from softnav.policy.protocol import AgentView, NavigationEnv, run_decision_agent
from softnav.policy.scene_encoding import view_features
from softnav.sim.env import make_env
from softnav.sim.renderers import choose_renderer
from softnav.sim.task import task_named
from softnav.teacher.decision_lists import MANIFEST, DecisionListWriter, DecisionRecord
from softnav.teacher.privileged import STRATEGIES, TeacherAgent
from softnav.types import Decision, EpisodeSpec, Frame
from softnav.workers import WorkerJob, spawn_pool, stop_pool


@dataclass(frozen=True)
class CollectJob(WorkerJob):
    """A decision-list collection on one split, as a worker process rebuilds it."""

    split: str = "train"
    render_threads: int | None = None
    task: str = "ovon"  # sim.task.TASKS: a multi-goal task's decisions carry each sub-task's instruction


@dataclass(frozen=True)
class CollectReport:
    """What one call to `collect_decision_lists` did."""

    out_dir: Path
    requested: int
    already_done: int
    ran: int
    decisions: int  # written by this call


class RecordingTeacher:
    """The teacher, plus a `DecisionRecord` of the agent's view and the teacher's labels per decision."""

    def __init__(
        self, teacher: TeacherAgent, episode: EpisodeSpec, categories: dict[int, str], features: FeatureConfig
    ) -> None:
        self.teacher = teacher
        self.name = teacher.name
        self.episode = episode
        self.categories = categories
        self.features = features
        self.records: list[DecisionRecord] = []

    def reset(self, episode: EpisodeSpec) -> None:
        if episode.episode_id != self.episode.episode_id:
            raise ValueError(f"recorder made for {self.episode.episode_id!r}, reset with {episode.episode_id!r}")
        self.records = []
        self.teacher.reset(episode)

    def observe(self, frame: Frame) -> None:
        self.teacher.observe(frame)

    def decide(self, view: AgentView) -> Decision:
        decision = self.teacher.decide(view)
        labels = self.teacher.last_labels
        if labels is None:
            raise RuntimeError("TeacherAgent.decide did not set last_labels")
        self.records.append(
            DecisionRecord(
                episode_id=self.episode.episode_id,
                scene_id=self.episode.scene_id,
                step=int(view.step),
                instruction=view.instruction,
                category=self.episode.subtasks[view.subtask].category
                if self.episode.subtasks
                else self.episode.object_category,
                strategy=self.teacher.strategy,
                features=view_features(view, self.features),
                best_frontier=int(labels.best_frontier),
                target_object=int(labels.goal_object) if labels.is_object_decision else -1,
                is_object_decision=bool(labels.is_object_decision),
                object_categories=[self.categories.get(int(obj.instance_key), "") for obj in view.objects],
                extra={"decision_index": int(view.decision_index), "rescue": bool(decision.rescue)},
            )
        )
        return decision


def strategy_for(index: int, strategies: tuple[str, ...] | list[str]) -> str:
    """Round-robin teacher strategy of the `index`-th chosen episode."""
    if not strategies:
        raise ValueError("collect strategies: expected at least one of best, closest, mixed")
    bad = [s for s in strategies if s not in STRATEGIES]
    if bad:
        raise ValueError(f"collect strategies {bad}: expected each to be one of {STRATEGIES}")
    return strategies[index % len(strategies)]


def choose_episodes(episodes: list[EpisodeSpec], n: int | None) -> list[EpisodeSpec]:
    """`n` episodes spread over every home (`in_rounds`' first `n`), then grouped home by home so
    each worker builds a home once."""
    if n is not None and n <= 0:
        raise ValueError(f"collect episodes {n}: expected a positive number")
    if n is not None and n > len(episodes):
        raise ValueError(f"collect episodes {n}: the split has only {len(episodes)} episodes")
    picked = in_rounds(episodes)[:n]
    order = {e.episode_id: i for i, e in enumerate(episodes)}
    return sorted(picked, key=lambda e: (e.scene_id, order[e.episode_id]))


def in_rounds(episodes: list[EpisodeSpec]) -> list[EpisodeSpec]:
    """Every home's first episode, then every home's second, and so on (homes sorted by id): a
    collection that stops at a sample cap has then drawn on every home alike, not only on the homes
    whose ids sort first. Episodes keep their order within a home."""
    by_scene: dict[str, list[EpisodeSpec]] = {}
    for e in episodes:
        by_scene.setdefault(e.scene_id, []).append(e)
    queues = [v for _, v in sorted(by_scene.items())]
    depth = max((len(q) for q in queues), default=0)
    return [q[i] for i in range(depth) for q in queues if i < len(q)]


_STATE: dict[str, Any] = {}


def seed_episode(episode_id: str, seed: int) -> None:
    """Seed the global generators from the episode alone, so a record never depends on the worker."""
    import torch

    value = stable_hash(f"{seed}:{episode_id}") % (2**32)
    random.seed(value)
    np.random.seed(value)
    torch.manual_seed(value)


def _init(job: CollectJob) -> None:
    import torch

    if job.render_threads == 1:
        torch.set_num_threads(1)
    cfg = job.config()
    _STATE.clear()
    _STATE.update(
        cfg=cfg,
        env=make_env(cfg.sim, job.data_dir, render_threads=job.render_threads, task=task_named(job.task)),
        episodes={e.episode_id: e for e in task_named(job.task).episodes(Path(job.data_dir), job.split)},
    )


def collect_episode(
    env: NavigationEnv, cfg: Config, episode: EpisodeSpec, strategy: str, seed: int
) -> list[DecisionRecord]:
    """Run the teacher on one episode; its decisions as records (privileged labels)."""
    categories = env.privileged_object_categories(episode)
    teacher = TeacherAgent(env, strategy=strategy, seed=seed, mix_best_probability=0.5)
    agent = RecordingTeacher(teacher, episode, categories, cfg.scene_encoder.features)
    run_decision_agent(env, agent, episode, cfg.protocol, cfg.mapping, camera_height=cfg.sim.camera_height)
    return agent.records


def _run(job: CollectJob, item: tuple[str, str]) -> tuple[str, list[DecisionRecord]]:
    if not _STATE:
        _init(job)
    episode_id, strategy = item
    seed_episode(episode_id, job.seed)
    return episode_id, collect_episode(_STATE["env"], _STATE["cfg"], _STATE["episodes"][episode_id], strategy, job.seed)


class CollectionError(RuntimeError):
    """A collection could not go on; everything written so far is kept for a resume."""


def ordered_in_workers(
    init: Callable[[Any], None],
    run: Callable[[Any, Any], Any],
    job: Any,
    items: list[Any],
    workers: int,
    state: dict[str, Any],
) -> Iterator[Any]:
    """`run(job, item)` for every item, yielded in item order: in this process (after `init(job)`,
    clearing the module's `state` at the end) or in `workers` spawned processes that each run
    `init(job)` once and die with this one. `init` and `run` must be module-level functions so
    they pickle. A worker that dies raises `CollectionError` instead of hanging the collection."""
    if workers == 1:
        try:
            init(job)
            for item in items:
                yield run(job, item)
        finally:
            state.clear()
        return
    pool = spawn_pool(min(workers, len(items)), init, (job,))
    try:
        yield from pool.map(functools.partial(run, job), items)
    except BrokenProcessPool as err:
        raise CollectionError(
            "a collection worker process died (killed, out of memory, or a crash in native code); what was"
            " written is kept, rerun to resume"
        ) from err
    finally:  # also when the caller stops early (enough samples): queued episodes are cancelled
        stop_pool(pool)


def _results(job: CollectJob, todo: list[tuple[str, str]], workers: int) -> Iterator[tuple[str, list[DecisionRecord]]]:
    if workers > 1:  # one ray-casting thread per worker process
        job = dataclasses.replace(job, render_threads=1)
    return ordered_in_workers(_init, _run, job, todo, workers, _STATE)


def collect_decision_lists(
    cfg: Config,
    preset: str,
    overrides: list[str],
    data_dir: Path,
    split: str,
    out_dir: Path,
    episodes: int | None,
    strategies: tuple[str, ...] | list[str] = STRATEGIES,
    workers: int = 1,
    episodes_per_shard: int = 1,
    progress: bool = True,
    task: str = "ovon",
) -> CollectReport:
    """Collect (or resume collecting) the teacher's decisions on `episodes` episodes of `split` of
    `task` (a multi-goal episode's decisions carry the instruction of the sub-task they were for)."""
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"collect workers {workers!r}: expected an integer >= 1")
    choose_renderer(cfg.sim.renderer)  # here, once, before any worker: says which; `gl` unavailable fails now
    chosen = choose_episodes(task_named(task).episodes(Path(data_dir), split), episodes)
    items = [(e.episode_id, strategy_for(i, tuple(strategies))) for i, e in enumerate(chosen)]
    writer = DecisionListWriter(out_dir, cfg.scene_encoder.features, episodes_per_shard=episodes_per_shard)
    todo = [item for item in items if not writer.is_complete(item[0])]
    already = len(items) - len(todo)
    job = CollectJob(
        preset=preset, overrides=tuple(overrides), seed=cfg.seed, data_dir=str(data_dir), split=split, task=task
    )
    written = 0
    bar = tqdm(total=len(items), initial=already, desc=f"collect {split}", unit="ep", disable=not progress)
    try:
        if todo:
            for episode_id, records in _results(job, todo, workers):
                for record in records:
                    writer.add(record)
                writer.end_episode(episode_id)
                written += len(records)
                bar.update(1)
                bar.set_postfix(decisions=written)
    finally:
        writer.close()
        bar.close()
    return CollectReport(Path(out_dir), len(items), already, len(todo), written)


def is_collected(out_dir: Path, split: str, data_dir: Path, episodes: int | None, task: str = "ovon") -> bool:
    """True when every chosen episode of `split` is listed complete in `out_dir`'s manifest."""
    path = Path(out_dir) / MANIFEST
    try:
        manifest = json.loads(path.read_text())
        done = {e for shard in manifest["shards"] for e in shard["episodes"]}
    except (FileNotFoundError, json.JSONDecodeError, KeyError, TypeError):
        return False
    chosen = choose_episodes(task_named(task).episodes(Path(data_dir), split), episodes)
    return all(e.episode_id in done for e in chosen)
