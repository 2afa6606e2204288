"""Helper for tests/test_evaluate_runner.py (and the worker functions of the collection-pool test
in tests/test_collect_decision_lists.py): runs `run_episodes` with a dummy worker.

Started as a subprocess so the test can SIGKILL or SIGTERM it mid-run and restart it.
Usage: python tests/evaluate_kill_script.py OUT_PATH N_EPISODES WORKERS
Environment: EVALUATE_TEST_SLEEP (seconds per episode), EVALUATE_TEST_INIT_DIR (if set, each
process's worker_init creates a file named by its pid there, and fails if it already exists).
"""

from __future__ import annotations

import os
import random
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from softnav.evaluate.runner import run_episodes

_STATE = {"initialised": False}


def episode_ids(n: int) -> list[str]:
    return [f"scene{i % 3}_ep{i:03d}" for i in range(n)]


def dummy_init() -> None:
    """Stands in for loading models: once per process, which the test checks by pid files."""
    init_dir = os.environ.get("EVALUATE_TEST_INIT_DIR")
    if init_dir:
        fd = os.open(Path(init_dir) / str(os.getpid()), os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        os.close(fd)
    _STATE["initialised"] = True


def dummy_worker(episode_id: str) -> dict[str, Any]:
    """A record that depends only on the id and the runner's per-episode seeding of global RNGs."""
    if not _STATE["initialised"]:
        raise RuntimeError("worker_init did not run in this process before its first episode")
    time.sleep(float(os.environ.get("EVALUATE_TEST_SLEEP", "0")))
    number = int(episode_id.rsplit("ep", 1)[1])
    draw = float(np.random.random())
    success = float(number % 3 != 0)
    return {
        "episode_id": episode_id,
        "scene_id": episode_id.split("_")[0],
        "split": "val_seen" if number % 2 else "val_unseen",
        "object_category": "chair",
        "success": success,
        "spl": round(success * draw, 6),
        "soft_spl": round(draw, 6),
        "distance_to_goal": round(3.0 * (1.0 - success) * draw, 6),
        "path_length": 5.0 + number,
        "geodesic_distance": 4.0 + number,
        "steps": 10 + number,
        "decisions": 1 + number % 5,
        "agent": "dummy",
        "seed": 0,
        "extra": {"np_draw": draw, "py_draw": random.random()},
    }


def dying_worker(episode_id: str) -> dict[str, Any]:
    """Dies like an OOM-killed process on the episode named 'die'."""
    if episode_id == "die":
        os._exit(3)
    _STATE["initialised"] = True
    return dummy_worker(f"scene0_ep{len(episode_id):03d}") | {"episode_id": episode_id}


def failing_init() -> None:
    raise RuntimeError("no weights at /nowhere")


def collect_init(job: str) -> None:
    """`teacher.collect.ordered_in_workers`'s per-process init."""
    _STATE["initialised"] = job == "job"


def collect_item(job: str, item: str) -> tuple[int, str]:
    """Dies like an OOM-killed process on the item named 'die'; else the item and this pid."""
    if item == "die":
        os._exit(3)
    if not _STATE["initialised"]:
        raise RuntimeError("init did not run in this process before its first item")
    return os.getpid(), item


if __name__ == "__main__":
    out, n, workers = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    report = run_episodes(episode_ids(n), dummy_worker, out, workers=workers, worker_init=dummy_init, progress=False)
    print(f"ran {report.ran} of {report.requested} ({report.already_done} already done)", flush=True)
