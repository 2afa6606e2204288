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
