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
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from softnav._configbase import ConfigError
from softnav.config import Config
from softnav.evaluate.agents import BuiltAgent, build_agent, check_agent
from softnav.evaluate.identity import run_identity
from softnav.evaluate.results import ResultsFileError, read_results, read_results_file
from softnav.evaluate.runner import BACKENDS, EpisodeBatch, RunReport, episode_seed, run_batches, seed_everything
from softnav.policy.protocol import EpisodeTrace, NavigationEnv, result_record, run_decision_agent, run_step_agent
from softnav.sim.env import is_scan_scene, make_env
from softnav.sim.hm3d import check_scenes
from softnav.sim.metrics import episode_scores
from softnav.sim.renderers import choose_renderer
from softnav.sim.task import task_named
from softnav.types import EpisodeSpec
from softnav.workers import WorkerJob


@dataclass(frozen=True)
class EvalJob(WorkerJob):
    """One agent on one split: everything a worker process needs to rebuild the run."""

    split: str = "val_seen"
    agent: str = ""
    workers: int = 1
    checkpoint: str | None = None
    figures_dir: str | None = None
    figure_ids: tuple[str, ...] = ()
    task: str = "ovon"  # sim.task.TASKS: ovon, goat, sg3d


def load_episodes(data_dir: Path, split: str, task: str = "ovon") -> list[EpisodeSpec]:
    """A split's episodes of a task (OVON's object goals by default)."""
    return task_named(task).episodes(Path(data_dir), split)


_ENVS: dict[tuple[str, str, str], NavigationEnv] = {}  # per process: (data dir, sim digest) -> env with its scene cache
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
    env = _env(job.data_dir, cfg, job.workers, job.task)
    episodes = {e.episode_id: e for e in load_episodes(Path(job.data_dir), job.split, job.task)}
    # Planned episodes visit the split's homes in turn (`select_episodes`), so a cache smaller
    # than the split rebuilds a home (navmesh, BVH: about 0.3 s) for almost every episode.
    # A built home holds a few MB, so a worker keeps every home of the split it runs.
    env.keep_scenes(len({e.scene_id for e in episodes.values()}))
    _JOBS[job] = dict(
        cfg=cfg,
        env=env,
        built=build_agent(job.agent, env, cfg, job.seed, job.checkpoint),
        episodes=episodes,
    )
    while len(_JOBS) > _KEEP_JOBS:
        _JOBS.popitem(last=False)
    return _JOBS[job]


def _env(data_dir: str, cfg: Config, workers: int, task: str = "ovon") -> NavigationEnv:
    """This process's environment for a data directory, sim config and task, with its scene cache."""
    env_key = (data_dir, cfg.digest("sim"), task)
    if env_key not in _ENVS:
        threads = 1 if workers > 1 else None  # one ray-casting thread per worker process
        _ENVS[env_key] = make_env(cfg.sim, data_dir, render_threads=threads, task=task_named(task))
    return _ENVS[env_key]


_CHECKED: set[tuple[str, str, float, str]] = set()  # per process: (data dir, sim digest, tolerance, episode id)


def _check_planned(episodes: list[EpisodeSpec], data_dir: Path, cfg: Config, workers: int, task: str = "ovon") -> None:
    """`check_episodes` on the planned episodes, each once per process (a reproduction plans every
    split nine times); the scenes built go to the environment a serial run then uses."""
    tolerance = cfg.eval.geodesic_tolerance
    key = (str(Path(data_dir).resolve()), cfg.digest("sim"), tolerance)
    todo = [e for e in episodes if (*key, e.episode_id) not in _CHECKED]
    if todo:
        _env(str(data_dir), cfg, workers, task).privileged_check_episodes(todo, tolerance)
        _CHECKED.update((*key, e.episode_id) for e in todo)


def _run(job: EvalJob, episode_id: str) -> dict[str, Any]:
    state = _job_state(job)
    cfg: Config = state["cfg"]
    env: NavigationEnv = state["env"]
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
    if job.task != "ovon":
        add_subtasks(record, env, episode, job.task)
    if cfg.perception.segmenter != "ground-truth":  # lines of earlier runs carry no key: ground truth
        record.extra["segmenter"] = cfg.perception.segmenter
    if job.figures_dir and episode_id in job.figure_ids:
        outcome = "success" if record.success else "failure"
        title = f"{job.agent} | {episode_id}: find the {episode.object_category} | {outcome}, SPL {record.spl:.2f}"
        draw_episode(env, episode, trace, Path(job.figures_dir) / f"{episode_id}.png", title=title)
    return record.to_json_dict()


def add_subtasks(record: Any, env: NavigationEnv, episode: EpisodeSpec, task: str) -> None:
    """A multi-goal line: its task, each sub-task's metrics (goal type, category, success, SPL,
    SoftSPL, distances, steps) and the share that succeeded (`partial_success`). The line's
    `success` is the task success (every sub-task; result lines hold 0 or 1), its `spl` and
    `soft_spl` the means over its sub-tasks, its `geodesic_distance` the first sub-task's from the
    start."""
    subtasks = env.subtask_metrics()  # type: ignore[attr-defined]
    for sub, spec in zip(subtasks, episode.subtasks, strict=True):
        sub["category"] = spec.category
    scores = episode_scores(subtasks)
    record.extra.update(task=task, subtasks=subtasks, partial_success=scores["partial_success"])
    record.geodesic_distance = float(subtasks[0]["start_distance"])


def draw_episode(env: NavigationEnv, episode: EpisodeSpec, trace: EpisodeTrace, out_png: Path, title: str = "") -> None:
    """A top-down picture of one episode: the home's navigable space, the agent's map, the path."""
    from softnav.evaluate.figures import plot_episode_topdown

    navigable, grid = env.privileged_navigable()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    path = np.asarray([episode.start_position, *trace.positions])
    explored = None
    if trace.occupancy is not None:  # the agent's explored map, resampled onto the home's grid
        rows, cols = np.indices(grid.shape)
        cells = trace.occupancy.grid.world_to_cell(grid.cell_to_world(np.stack([rows, cols], axis=-1)))
        inside = trace.occupancy.grid.in_bounds(cells)
        explored = np.zeros(grid.shape, dtype=bool)
        explored[inside] = trace.occupancy.explored[cells[inside][:, 0], cells[inside][:, 1]]
    plot_episode_topdown(
        navigable=navigable,
        grid=grid,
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
    """One job, the episode ids it runs, the results file they go to, and the run identity that
    file's header records (`identity.run_identity`)."""

    job: EvalJob
    episode_ids: tuple[str, ...]
    out: Path
    identity: dict[str, Any] | None = None
    backend: str = "process"  # eval.backend: where the episodes run (runner.BACKENDS)
    ray_address: str = ""  # eval.ray_address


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
    digests: dict[Any, str] | None = None,
    episode_ids: Sequence[str] | None = None,
    task: str = "ovon",
    scenes: Sequence[str] | None = None,
) -> PlannedEval:
    """Check the agent, the output and the config; choose (the first `episodes`, or exactly
    `episode_ids`, e.g. those another system's imported run covers; only in the homes `scenes`
    when given, e.g. the learning study's held-out train homes) and check the episodes; take the
    run's identity. Nothing runs yet (the benchmark must exist)."""
    check_agent(agent, checkpoint, cfg)  # the config's own counts (sim.max_steps, ...) were checked when it loaded
    if isinstance(workers, bool) or not isinstance(workers, int) or workers <= 0:
        raise ConfigError(f"--workers {workers!r}: expected a positive integer")
    if Path(out).is_dir():
        raise ResultsFileError(f"--out {out}: is a directory; expected a results file (JSON lines)")
    chosen = load_episodes(data_dir, split, task)
    if scenes is not None:
        homes = set(scenes)
        unknown = sorted(homes - {e.scene_id for e in chosen})
        if unknown or not homes:
            raise ConfigError(
                f"--scenes: {unknown[:5] or 'none given'}: expected homes of split '{split}' of {data_dir}"
            )
        chosen = [e for e in chosen if e.scene_id in homes]
    chosen = select_episodes(chosen, None if episode_ids is not None else episodes)
    if episode_ids is not None:
        unknown = sorted(set(episode_ids) - {e.episode_id for e in chosen})
        if unknown:
            raise ConfigError(f"{len(unknown)} episode(s) are not in split '{split}' of {data_dir}: {unknown[:5]}")
        wanted = set(episode_ids)
        chosen = [e for e in chosen if e.episode_id in wanted]
    scans = [e.scene_id for e in chosen if is_scan_scene(e.scene_id)]
    check_scenes(scans, cfg.sim.scenes_dir, cfg.sim.scan_up, cfg.sim.scan_front)
    choose_renderer(cfg.sim.renderer)  # here, once, before any worker: says which; `gl` unavailable fails now
    _check_planned(chosen, data_dir, cfg, workers, task)
    ids = [e.episode_id for e in chosen]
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
        task=task,
    )
    if cfg.eval.backend not in BACKENDS:
        raise ConfigError(f"eval.backend {cfg.eval.backend!r}: expected one of {', '.join(BACKENDS)}")
    identity = run_identity(cfg, agent, split, data_dir, checkpoint, digests, task)
    return PlannedEval(job, tuple(ids), out, identity, cfg.eval.backend, cfg.eval.ray_address)


def evaluate_jobs(plans: list[PlannedEval], progress: bool = True) -> list[RunReport]:
    """Run (or resume) several planned evaluations through one pool of the workers they were
    planned for; one report per plan."""
    if len({plan.job.workers for plan in plans}) > 1:
        raise ValueError("every planned evaluation of one pool must be planned with the same number of workers")
    if len({(plan.backend, plan.ray_address) for plan in plans}) > 1:
        raise ValueError("every planned evaluation of one pool must be planned with the same backend and Ray address")
    for plan in plans:  # OVON's ids repeat across splits: a resume must not take another split's line for done
        stored = read_results_file(plan.out) if plan.out.is_file() else None
        # a file with a header is checked whole against the run's identity by its writer
        other = {r["split"] for r in stored.records} - {plan.job.split} if stored and stored.header is None else set()
        if other:
            raise ResultsFileError(
                f"{plan.out} holds lines of split(s) {sorted(other)}, not '{plan.job.split}'; an evaluation writes one"
                " split per results file (pick another --out)"
            )
    for plan in plans:
        plan.out.parent.mkdir(parents=True, exist_ok=True)
    batches = [EpisodeBatch(plan.out, plan.episode_ids, plan.job, plan.identity, about(plan.job)) for plan in plans]
    workers, seed = (plans[0].job.workers, plans[0].job.seed) if plans else (1, 0)
    backend, address = (plans[0].backend, plans[0].ray_address) if plans else ("process", "")
    init = functools.partial(_init_worker, workers)
    return run_batches(batches, _run, workers, init, progress, seed, backend=backend, ray_address=address)


def about(job: EvalJob) -> dict[str, Any]:
    """What a results header says for people: how the run was asked for (not part of its identity)."""
    return {"preset": job.preset, "overrides": list(job.overrides)}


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
    if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n <= 0):
        raise ConfigError(f"--episodes {n!r}: expected a positive integer")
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
