"""Shared fixtures: one small generated benchmark for the tests that need real episodes."""

from __future__ import annotations

from pathlib import Path

import pytest

from softnav.config import Config, load_config
from softnav.sim.benchmark import ensure_benchmark

MICRO_OVERRIDES = [
    "dataset.homes={train: 1, val_seen: 2, val_seen_synonyms: 1, val_unseen: 1}",
    "dataset.episodes_per_home=3",
]


@pytest.fixture(scope="session")
def micro_benchmark(tmp_path_factory: pytest.TempPathFactory) -> tuple[Config, Path]:
    """A five-home benchmark generated once per test session (a few seconds)."""
    cfg = load_config("micro", MICRO_OVERRIDES, seed=0)
    data_dir = tmp_path_factory.mktemp("benchmark")
    ensure_benchmark(data_dir, cfg, progress=False)
    return cfg, data_dir


# two multi-goal episodes per home and task, on the micro benchmark's homes
TASK_OVERRIDES = ["multigoal.goat_episodes_per_home=2", "multigoal.sg3d_episodes_per_home=2"]


@pytest.fixture(scope="session")
def micro_tasks(micro_benchmark: tuple[Config, Path]) -> tuple[Config, Path]:
    """GOAT and SG3D episodes generated once per test session into the micro benchmark."""
    from softnav.sim.multigoal import ensure_task_benchmark

    _, data_dir = micro_benchmark
    cfg = load_config("micro", MICRO_OVERRIDES + TASK_OVERRIDES, seed=0)
    for task in ("goat", "sg3d"):
        ensure_task_benchmark(data_dir, cfg, task, progress=False)
    return cfg, data_dir
