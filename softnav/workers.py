"""Spawned worker processes that die with their parent and can be stopped at once.

Shared by the episode runner (`evaluate.runner`) and the teacher collections (`teacher.collect`):
a long job must survive a kill of its parent without leaving orphans that keep computing, and a
worker that dies (killed, out of memory, a crash in native code) must end the job with an error,
never hang it, which is why these use `ProcessPoolExecutor` (it notices a dead worker) rather
than `multiprocessing.Pool` (whose `imap` waits for it forever).
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import signal
import sys
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from softnav.config import Config

_PR_SET_PDEATHSIG = 1  # linux/prctl.h


@dataclass(frozen=True)
class WorkerJob:
    """What a spawned worker needs to rebuild a run's configuration: plain, picklable data. Each
    job kind (an evaluation, a decision-list or an SFT-sample collection) adds its own fields."""

    preset: str
    overrides: tuple[str, ...]
    seed: int
    data_dir: str

    def config(self) -> Config:
        from softnav.config import load_config

        return load_config(self.preset, list(self.overrides), seed=self.seed)


def die_with_parent(parent_pid: int) -> None:
    """Ask Linux to kill this worker when the parent dies, so a SIGKILLed run leaves no orphans."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)


def _init_child(parent_pid: int, init: Callable[..., None], args: tuple[Any, ...]) -> None:
    die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the parent, which stops the pool
    init(*args)


def spawn_pool(workers: int, init: Callable[..., None], args: tuple[Any, ...] = ()) -> ProcessPoolExecutor:
    """`workers` spawned processes (torch and forked threads do not mix), each running `init(*args)`
    once; they die with this process. `init` must be picklable (a module-level function)."""
    return ProcessPoolExecutor(
        max_workers=workers,
        mp_context=mp.get_context("spawn"),
        initializer=_init_child,
        initargs=(os.getpid(), init, args),
    )


def stop_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel queued work and end the worker processes now, not after their current task."""
    processes = list(getattr(pool, "_processes", {}).values())  # no public API to reach them
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        if process.is_alive():
            process.terminate()
    for process in processes:
        process.join(timeout=5)
