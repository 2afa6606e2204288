"""Single-step loss spikes of SFT runs, and whether the run's loss stays higher after them
(docs/results-learning-study.md, the replicate of the 4,800-sample point).

A spike is a step whose training loss exceeds the median of the `WINDOW` steps before it by more
than `THRESHOLD` nats. For each spike: its step, its loss, that median, and the mean loss of the
`WINDOW` steps after it minus that of the `WINDOW` steps before it (a lasting rise is positive).
Then each run's mean loss over consecutive blocks of `WINDOW` steps, side by side.

Usage: python scripts/loss_spikes.py POINT [POINT ...]   (`softnav train study --out` directories)
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from softnav.pipeline.learning_study import training_curve

WINDOW = 50
THRESHOLD = 0.7  # nats above the preceding median


def spikes(loss: np.ndarray, window: int = WINDOW, threshold: float = THRESHOLD) -> list[tuple[int, float, float]]:
    """(index, preceding median, mean after − mean before) of every spike with a full window each side."""
    out = []
    for i in range(window, len(loss) - window):
        before = loss[i - window : i]
        if loss[i] > np.median(before) + threshold:
            out.append((i, float(np.median(before)), float(loss[i + 1 : i + 1 + window].mean() - before.mean())))
    return out


def main(args: list[str]) -> None:
    if not args:
        raise SystemExit(__doc__)
    curves = [(Path(a).name, training_curve(Path(a))) for a in args]
    for name, curve in curves:
        print(f"{name}: {len(curve.steps)} steps")
        for i, median, rise in spikes(curve.loss):
            print(
                f"  step {curve.steps[i]}: loss {curve.loss[i]:.2f}, median before {median:.2f},"
                f" after - before {rise:+.3f}"
            )
    longest = max(len(c.loss) for _, c in curves)
    print("\nfrom step | " + " | ".join(name for name, _ in curves))
    for start in range(0, longest - WINDOW + 1, WINDOW):
        cells = [
            f"{c.loss[start : start + WINDOW].mean():.3f}" if start + WINDOW <= len(c.loss) else "–" for _, c in curves
        ]
        print(f"{start + 1} | " + " | ".join(cells))


if __name__ == "__main__":
    main(sys.argv[1:])
