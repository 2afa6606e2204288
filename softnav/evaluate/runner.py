"""Resumable parallel episode runner.

One call runs one or more batches, each a results file and the episode ids it must hold
(`softnav reproduce` gives all its agents and splits to one pool, so worker processes start
and import torch once, not once per agent and split). Episodes run in worker processes
started with the 'spawn' context (torch and forked threads do not mix); each process builds
its heavy state once through `worker_init`. Only the parent writes the results files, one
whole line per finished episode, so a kill at any moment loses at most the episodes in
flight, and a restart runs exactly those that have no line yet.

Each episode is seeded from its own id (`episode_seed`) just before it runs, so the content of
a line never depends on which process ran it or in what order; only the order of lines does.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pickle
import random
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Hashable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from softnav.evaluate.results import ResultsWriter
from softnav.workers import spawn_pool, stop_pool

BACKENDS = ("process", "ray")  # where episodes run: this machine's process pool, or Ray actors
Worker = Callable[[str], dict[str, Any]]
BatchWorker = Callable[[Hashable, str], dict[str, Any]]  # (batch key, episode id) -> record


class EpisodeFailedError(RuntimeError):
    """A worker raised while running an episode; lines already written are kept for resume."""


@dataclass(frozen=True)
class EpisodeBatch:
    """The episodes one results file must hold; `key` tells the worker which run they belong to.

    `identity` is the run the file must belong to (`results.IDENTITY_FIELDS`; written as its
    header when the file is new, checked against it when resuming); None skips the check.
    """

    out_path: Path
    episode_ids: Sequence[str]
    key: Hashable = None
    identity: Mapping[str, Any] | None = None
    about: Mapping[str, Any] | None = None


@dataclass(frozen=True)
class RunReport:
    """What one run did for one results file."""

    out_path: Path
    requested: int
    already_done: int
    ran: int
    episode_seconds: float = 0.0  # summed over the episodes run now, in whichever process ran them


def episode_seed(episode_id: str, base_seed: int = 0) -> int:
    """A 32-bit seed from the episode id (and a run's base seed), stable across processes.

    Python's `hash` of a str is salted per process, so a digest is used instead.
    """
    digest = hashlib.sha256(f"{base_seed}:{episode_id}".encode()).digest()
    return int.from_bytes(digest[:4], "little")


def seed_everything(seed: int) -> None:
    """Seed Python's, numpy's and (if loaded) torch's global generators."""
    random.seed(seed)
    np.random.seed(seed)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.manual_seed(seed)


# Per-process state of a spawned worker: set once by `init_process`.
_STATE: dict[str, Any] = {}


def init_process(worker: Worker, worker_init: Callable[[], Any] | None, seed: int) -> None:
    """Set up one worker process (a pool's or a Ray actor's): its worker, seed and `worker_init`."""
    _STATE.update(worker=worker, seed=seed)
    seed_everything(episode_seed("__worker_init__", seed))
    try:
        if worker_init is not None:
            worker_init()
    except Exception:
        # Reported with the first episode this process is given, rather than breaking the pool.
        _STATE["init_error"] = traceback.format_exc()


_Outcome = tuple[int, str, "dict[str, Any] | None", "str | None", float]  # batch, id, record, error, seconds


def run_one(batch: int, key: Hashable, episode_id: str) -> _Outcome:
    """Run one episode in a worker; a failure comes back as its traceback text, not an exception."""
    if "init_error" in _STATE:
        return batch, episode_id, None, "worker_init failed in this worker process:\n" + _STATE["init_error"], 0.0
    seed_everything(episode_seed(episode_id, _STATE["seed"]))
    began = time.perf_counter()
    try:
        record = _STATE["worker"](key, episode_id)
        return batch, episode_id, record, None, time.perf_counter() - began
    except Exception:
        return batch, episode_id, None, traceback.format_exc(), 0.0


def _keyless(worker: Worker, key: Hashable, episode_id: str) -> dict[str, Any]:
    return worker(episode_id)


def _check_ids(episode_ids: Sequence[str]) -> None:
    if isinstance(episode_ids, str):
        raise TypeError("episode_ids must be a list of episode id strings, got a single string")
    bad = [eid for eid in episode_ids if not isinstance(eid, str) or not eid]
    if bad:
        raise ValueError(f"episode_ids must be non-empty strings; got {bad[:5]!r}")
    seen: set[str] = set()
    duplicates = sorted({eid for eid in episode_ids if eid in seen or seen.add(eid)})
    if duplicates:
        raise ValueError(f"episode_ids lists some ids more than once: {duplicates[:10]}")


def _check_inputs(batches: Sequence[EpisodeBatch], worker: Callable[..., Any], workers: int) -> None:
    for batch in batches:
        _check_ids(batch.episode_ids)
    paths = [Path(batch.out_path).resolve() for batch in batches]
    if len(set(paths)) != len(paths):
        raise ValueError("two batches write the same results file; give each batch its own out_path")
    if not callable(worker):
        raise TypeError(f"worker must be callable (episode_id -> record dict), got {type(worker).__name__}")
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")


def _check_picklable(name: str, fn: Callable[..., Any] | None) -> None:
    try:
        pickle.dumps(fn)
    except Exception as err:
        raise TypeError(
            f"{name} must be picklable (a module-level function or functools.partial of one) because"
            f" spawned worker processes receive it by pickling: {err}"
        ) from err


_Task = tuple[int, Hashable, str]  # batch index, batch key, episode id


def _serial(
    todo: list[_Task], worker: BatchWorker, worker_init: Callable[[], Any] | None, seed: int
) -> Iterator[_Outcome]:
    seed_everything(episode_seed("__worker_init__", seed))
    if worker_init is not None:
        worker_init()
    _STATE.update(worker=worker, seed=seed)
    try:
        for task in todo:
            yield run_one(*task)
    finally:
        _STATE.clear()


def _as_completed(pool: ProcessPoolExecutor, todo: list[_Task]) -> Iterator[_Outcome]:
    """Results as episodes finish; a worker process that dies is an error, never a hang."""
    pending: dict[Future, str] = {pool.submit(run_one, *task): task[2] for task in todo}
    for future in as_completed(pending):
        try:
            yield future.result()
        except BrokenProcessPool as err:
            raise EpisodeFailedError(
                f"a worker process died while episode {pending[future]!r} was queued or in flight (killed, out of"
                " memory, or a crash in native code); finished lines are kept, rerun to resume"
            ) from err


class _Terminated(SystemExit):
    """SIGTERM in the parent, raised as an exception so the pool's workers are terminated."""


def _raise_terminated(signum: int, frame: Any) -> None:
    raise _Terminated(128 + signum)


def run_episodes(
    episode_ids: Sequence[str],
    worker: Worker,
    out_path: str | os.PathLike[str],
    workers: int = 1,
    worker_init: Callable[[], Any] | None = None,
    progress: bool = True,
    seed: int = 0,
) -> RunReport:
    """Run every episode that has no line in `out_path` yet, appending one line per episode.

    `worker(episode_id)` returns the episode's record (RESULT_FIELDS at least, with the same
    episode_id). With `workers == 1` episodes run in this process; otherwise in `workers`
    spawned processes, so `worker` and `worker_init` must be picklable. `worker_init()` runs
    once per process before its first episode (load models there, into module globals).
    Before each episode the global RNGs (random, numpy, torch) are seeded with
    `episode_seed(episode_id, seed)`; with `workers == 1` that reseeds this process's globals.
    A worker exception stops the run with `EpisodeFailedError`; finished lines are kept.
    """
    if not callable(worker):
        raise TypeError(f"worker must be callable (episode_id -> record dict), got {type(worker).__name__}")
    batch = EpisodeBatch(Path(out_path), episode_ids)
    _check_ids(episode_ids)  # before the list is copied, so a single string is refused as one
    return run_batches([batch], functools.partial(_keyless, worker), workers, worker_init, progress, seed)[0]


def run_batches(
    batches: Sequence[EpisodeBatch],
    worker: BatchWorker,
    workers: int = 1,
    worker_init: Callable[[], Any] | None = None,
    progress: bool = True,
    seed: int = 0,
    backend: str = "process",
    ray_address: str = "",
) -> list[RunReport]:
    """`run_episodes` for several results files through one pool of worker processes.

    `worker(batch.key, episode_id)` returns the record of an episode of that batch; a worker
    builds what a key needs on first use and keeps it. Reports come back in batch order.
    `backend="ray"` runs the episodes on `workers` Ray actors instead (`evaluate.ray_runner`;
    at `ray_address`, else a local Ray); this process still writes every line.
    """
    _check_inputs(batches, worker, workers)
    if backend not in BACKENDS:
        raise ValueError(f"backend {backend!r}: expected one of {', '.join(BACKENDS)}")
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise TypeError(f"seed must be an integer, got {seed!r}")
    with ExitStack() as files:
        writers = open_writers(batches, files)
        return _run_batches(batches, writers, worker, workers, worker_init, progress, seed, backend, ray_address)


def open_writers(batches: Sequence[EpisodeBatch], stack: ExitStack) -> list[ResultsWriter]:
    """Lock, check and open every batch's results file before any episode runs, so that a file
    that is not results, holds another run or has another writer stops the run at once. The
    files close (and unlock) with `stack`; any backend that runs episodes appends through these."""
    return [stack.enter_context(ResultsWriter.open(b.out_path, b.identity, b.about)) for b in batches]


def _run_batches(
    batches: Sequence[EpisodeBatch],
    writers: list[ResultsWriter],
    worker: BatchWorker,
    workers: int,
    worker_init: Callable[[], Any] | None,
    progress: bool,
    seed: int,
    backend: str = "process",
    ray_address: str = "",
) -> list[RunReport]:
    done = [writer.done_ids.copy() for writer in writers]
    todo: list[_Task] = [
        (index, batch.key, eid) for index, batch in enumerate(batches) for eid in batch.episode_ids
        if eid not in done[index]
    ]  # fmt: skip
    requested = sum(len(batch.episode_ids) for batch in batches)
    missing = [0] * len(batches)
    for index, _, _ in todo:
        missing[index] += 1
    already = [len(batch.episode_ids) - missing[i] for i, batch in enumerate(batches)]
    ran = [0] * len(batches)
    seconds = [0.0] * len(batches)

    def reports() -> list[RunReport]:
        return [
            RunReport(Path(batch.out_path), len(batch.episode_ids), already[i], ran[i], seconds[i])
            for i, batch in enumerate(batches)
        ]

    if not todo:
        return reports()

    in_main_thread = threading.current_thread() is threading.main_thread()
    previous_handler = signal.signal(signal.SIGTERM, _raise_terminated) if in_main_thread else None
    bar = tqdm(total=requested, initial=requested - len(todo), disable=not progress, desc="episodes", unit="ep")
    successes = 0.0
    pool: ProcessPoolExecutor | None = None
    ray_session = None
    try:
        if backend == "ray":
            from softnav.evaluate.ray_runner import RaySession

            ray_session = RaySession(min(workers, len(todo)), worker, worker_init, seed, ray_address)
            results = ray_session.outcomes(todo)
        elif workers == 1:
            results: Iterator[_Outcome] = _serial(todo, worker, worker_init, seed)
        else:
            _check_picklable("worker", worker)
            _check_picklable("worker_init", worker_init)
            pool = spawn_pool(min(workers, len(todo)), init_process, (worker, worker_init, seed))
            results = _as_completed(pool, todo)
        for index, episode_id, record, error, elapsed in results:
            if error is not None:
                raise EpisodeFailedError(f"episode {episode_id!r} failed in its worker:\n{error}")
            if not isinstance(record, dict) or record.get("episode_id") != episode_id:
                got = record.get("episode_id") if isinstance(record, dict) else type(record).__name__
                raise EpisodeFailedError(
                    f"worker returned a record for {got!r} when asked for episode {episode_id!r};"
                    " it must return a dict whose episode_id is the one it was given"
                )
            writers[index].append(record)
            ran[index] += 1
            seconds[index] += elapsed
            successes += float(record["success"])
            bar.update(1)
            bar.set_postfix(sr=f"{successes / sum(ran):.2f}")
        if pool is not None:
            pool.shutdown(wait=True)
            pool = None
    finally:
        if pool is not None:
            stop_pool(pool)
        if ray_session is not None:
            ray_session.stop()
        bar.close()
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous_handler if previous_handler is not None else signal.SIG_DFL)
    return reports()
