"""Configuration of evaluation runs."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class EvalConfig:
    """Defaults of `softnav eval`; every one can be overridden on the command line."""

    splits: list[str] = field(default_factory=lambda: ["val_seen", "val_seen_synonyms", "val_unseen"])
    episodes_per_split: int = 120
    workers: int = 2
    figures: int = 0  # per-episode top-down figures to draw, from the first episodes
    recogniser: str = "ground-truth"  # frontier baselines: "ground-truth" (privileged) | "encoder" (--checkpoint)
    recogniser_threshold: float = 0.5  # encoder recogniser: least grounding probability of a goal


@dataclass
class ReproduceConfig:
    """`softnav reproduce`: how much SFT data to distil (the paper: ~1,200 samples)."""

    sft_samples: int = 1200
