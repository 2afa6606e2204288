"""Held-out validation by scene: the one rule every trainer uses to keep homes aside.

Whole scenes, never single decisions, go to validation, so a held-out score says how a part does
in homes it has not seen. Decision records (the encoder) and SFT samples (the policy) both carry
a `scene_id`; anything else that does can be split the same way.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, TypeVar

import numpy as np


class HasScene(Protocol):
    scene_id: str


T = TypeVar("T", bound=HasScene)


def split_by_scene(items: Sequence[T], val_fraction: float, seed: int) -> tuple[list[T], list[T]]:
    """(train, val): a seeded share of scenes goes to val; at least one scene stays in train."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    scenes = sorted({s.scene_id for s in items})
    n_val = min(len(scenes) - 1, round(val_fraction * len(scenes))) if len(scenes) > 1 else 0
    if val_fraction > 0 and len(scenes) > 1:
        n_val = max(n_val, 1)
    order = np.random.default_rng(seed).permutation(len(scenes))
    val_scenes = {scenes[i] for i in order[:n_val]}
    return [s for s in items if s.scene_id not in val_scenes], [s for s in items if s.scene_id in val_scenes]
