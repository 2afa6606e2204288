"""`softnav eval`: agents over splits of the embedded benchmark, resumable and parallel.

Each worker process builds the environment and agent of an `EvalJob` on its first episode of
that job and keeps them (`_job_state`), then runs episodes by id (`_run`); the parent appends one
line per finished episode (`runner.run_batches`). `evaluate_jobs` runs many jobs (agents and
splits) through one pool; `evaluate` is one planned job. Every episode is seeded from its own id, so
lines do not depend on which process ran them, nor on which other jobs shared the pool.
"""

from __future__ import annotations

import functools
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from softnav.config import Config, load_config
from softnav.evaluate.agents import BuiltAgent, build_agent, check_agent
from softnav.evaluate.results import read_results
from softnav.evaluate.runner import EpisodeBatch, RunReport, episode_seed, run_batches, seed_everything
from softnav.policy.protocol import EpisodeTrace, result_record, run_decision_agent, run_step_agent
from softnav.sim.benchmark import load_episodes
from softnav.sim.env import NavEnv, SceneStore
from softnav.types import EpisodeSpec


@dataclass(frozen=True)
class EvalJob:
    """Everything a worker process needs to rebuild the run (picklable, plain data)."""

    preset: str
    overrides: tuple[str, ...]
    data_dir: str
    split: str
    agent: str
    seed: int
    workers: int = 1
    checkpoint: str | None = None
    figures_dir: str | None = None
    figure_ids: tuple[str, ...] = ()

    def config(self) -> Config:
        return load_config(self.preset, list(self.overrides), seed=self.seed)


_ENVS: dict[tuple[str, str], NavEnv] = {}  # per process: (data dir, sim digest) -> env with its scene cache
_JOBS: OrderedDict[EvalJob, dict[str, Any]] = OrderedDict()  # per process: the newest jobs' agents
_KEEP_JOBS = 2  # jobs arrive in order, so a worker rarely goes back further than the previous one


def _init_worker(workers: int) -> None:
    if workers > 1:
        import torch

        torch.set_num_threads(1)  # two processes with two threads each oversubscribe two cores badly


def _job_state(job: EvalJob) -> dict[str, Any]:
    """The config, environment, agent and episodes of `job`, built in this process on first use."""
    if job in _JOBS:
        _JOBS.move_to_end(job)
        return _JOBS[job]
    cfg = job.config()
    env_key = (job.data_dir, cfg.digest("sim"))
    if env_key not in _ENVS:
        threads = 1 if job.workers > 1 else None  # one ray-casting thread per worker process
        _ENVS[env_key] = NavEnv(cfg.sim, SceneStore(Path(job.data_dir) / "homes", cfg.sim, render_threads=threads))
    env = _ENVS[env_key]
    _JOBS[job] = dict(
        cfg=cfg,
        env=env,
        built=build_agent(job.agent, env, cfg, job.seed, job.checkpoint),
        episodes={e.episode_id: e for e in load_episodes(Path(job.data_dir), job.split)},
    )
    while len(_JOBS) > _KEEP_JOBS:
        _JOBS.popitem(last=False)
    return _JOBS[job]


def _run(job: EvalJob, episode_id: str) -> dict[str, Any]:
    state = _job_state(job)
    cfg: Config = state["cfg"]
    env: NavEnv = state["env"]
    built: BuiltAgent = state["built"]
    episode: EpisodeSpec = state["episodes"][episode_id]
    seed_everything(episode_seed(episode_id, job.seed))  # again: building the job may have drawn numbers
    if built.steps_itself:
        counters, trace = run_step_agent(env, built.agent, episode)
    else:
        counters, trace = run_decision_agent(
            env, built.agent, episode, cfg.protocol, cfg.mapping, cfg.sim.camera_height, cfg.perception
        )
    record = result_record(
        episode, job.agent, job.seed, env.get_metrics(), counters, steps=env.steps, stop_called=env.stop_called
    )
    record.extra.update(built.extra)
    if cfg.perception.segmenter != "ground-truth":  # lines of earlier runs carry no key: ground truth
        record.extra["segmenter"] = cfg.perception.segmenter
    if job.figures_dir and episode_id in job.figure_ids:
        outcome = "success" if record.success else "failure"
        title = f"{job.agent} | {episode_id}: find the {episode.object_category} | {outcome}, SPL {record.spl:.2f}"
        draw_episode(env, episode, trace, Path(job.figures_dir) / f"{episode_id}.png", title=title)
    return record.to_json_dict()


def draw_episode(env: NavEnv, episode: EpisodeSpec, trace: EpisodeTrace, out_png: Path, title: str = "") -> None:
    """A top-down picture of one episode: the home's navigable space, the agent's map, the path."""
    from softnav.evaluate.figures import plot_episode_topdown

    assert env.scene is not None
    nav = env.scene.nav
    out_png.parent.mkdir(parents=True, exist_ok=True)
    path = np.asarray([episode.start_position, *trace.positions])
    explored = None
    if trace.occupancy is not None:  # the agent's explored map, resampled onto the home's grid
        rows, cols = np.indices(nav.grid.shape)
        cells = trace.occupancy.grid.world_to_cell(nav.grid.cell_to_world(np.stack([rows, cols], axis=-1)))
        inside = trace.occupancy.grid.in_bounds(cells)
        explored = np.zeros(nav.grid.shape, dtype=bool)
        explored[inside] = trace.occupancy.explored[cells[inside][:, 0], cells[inside][:, 1]]
    plot_episode_topdown(
        navigable=nav.navigable,
        grid=nav.grid,
        explored=explored,
        frontier_grid=trace.occupancy.grid if trace.occupancy is not None else None,
        path=path,
        start=np.asarray(episode.start_position),
        goals=np.asarray([g.position for g in episode.goals]),
        out_png=out_png,
        frontiers=trace.frontiers or None,
        targets=np.asarray([d.target for d in trace.targets if not d.rescue]).reshape(-1, 3),
        title=title or f"{episode.episode_id}: find the {episode.object_category}",
    )


@dataclass(frozen=True)
class PlannedEval:
    """One job, the episode ids it runs, and the results file they go to."""

    job: EvalJob
    episode_ids: tuple[str, ...]
    out: Path


def plan_eval(
    cfg: Config,
    preset: str,
    overrides: list[str],
    data_dir: Path,
    split: str,
    agent: str,
    episodes: int | None,
    out: Path,
    workers: int,
    checkpoint: str | None = None,
    figures_dir: Path | None = None,
    n_figures: int = 0,
) -> PlannedEval:
    """Check the agent and choose the episodes; nothing runs yet (the benchmark must exist)."""
    check_agent(agent, checkpoint, cfg)
    ids = [e.episode_id for e in select_episodes(load_episodes(data_dir, split), episodes)]
    job = EvalJob(
        preset=preset,
        overrides=tuple(overrides),
        data_dir=str(data_dir),
        split=split,
        agent=agent,
        seed=cfg.seed,
        workers=workers,
        checkpoint=checkpoint,
        figures_dir=str(figures_dir) if figures_dir else None,
        figure_ids=tuple(ids[:n_figures]),
    )
    return PlannedEval(job, tuple(ids), out)


def evaluate_jobs(plans: list[PlannedEval], progress: bool = True) -> list[RunReport]:
    """Run (or resume) several planned evaluations through one pool of the workers they were
    planned for; one report per plan."""
    if len({plan.job.workers for plan in plans}) > 1:
        raise ValueError("every planned evaluation of one pool must be planned with the same number of workers")
    for plan in plans:
        plan.out.parent.mkdir(parents=True, exist_ok=True)
    batches = [EpisodeBatch(plan.out, plan.episode_ids, plan.job) for plan in plans]
    workers, seed = (plans[0].job.workers, plans[0].job.seed) if plans else (1, 0)
    return run_batches(batches, _run, workers, functools.partial(_init_worker, workers), progress, seed)


def evaluate(plan: PlannedEval, progress: bool = True) -> tuple[RunReport, list[dict[str, Any]]]:
    """Run (or resume) one planned evaluation; returns the report and this run's result lines."""
    (report,) = evaluate_jobs([plan], progress)
    return report, planned_lines(plan)


def planned_lines(plan: PlannedEval) -> list[dict[str, Any]]:
    """The result lines of the plan's episodes; a file may hold more, from a longer earlier run."""
    wanted = set(plan.episode_ids)
    return [r for r in read_results(plan.out) if r["episode_id"] in wanted]


def select_episodes(episodes: list[EpisodeSpec], n: int | None) -> list[EpisodeSpec]:
    """The first `n` episodes in a fixed interleaved order: one per home in turn, so a short run
    still covers many homes rather than all episodes of the first few."""
    if n is not None and n <= 0:
        raise ValueError(f"--episodes {n}: expected a positive number")
    by_scene: dict[str, list[EpisodeSpec]] = {}
    for e in episodes:
        by_scene.setdefault(e.scene_id, []).append(e)
    order: list[EpisodeSpec] = []
    queues = [list(v) for _, v in sorted(by_scene.items())]
    while any(queues):
        for queue in queues:
            if queue:
                order.append(queue.pop(0))
    if n is not None and n > len(order):
        raise ValueError(f"--episodes {n}: the split has only {len(order)} episodes")
    return order if n is None else order[:n]
