"""How often a choice without the LM picks the teacher's frontier, on the learning study's held-out
frontier decisions: a uniformly random frontier (its expected agreement) and the frontier nearest
the agent. The chance level that `target = teacher's` of a frontier-only point is read against.

The held-out decisions are those `softnav train study` scores with `decision.encoder_stop`: the
pool's split by scene (`sft.val_fraction`, `sft.seed`), the teacher's frontier decisions only.
Distances are on the floor plane (x, z), as the agent's guardrail measures them.

Run: python scripts/frontier_choice_baselines.py SAMPLES_DIR [--preset tiny]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from softnav.config import load_config
from softnav.pipeline.learning_study import study_split
from softnav.teacher.sft_samples import load_sft_samples
from softnav.train.data import lm_decisions
from softnav.types import FRONTIER


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("samples", type=Path, help="an SFT sample directory (softnav train sft-samples --out)")
    parser.add_argument("--preset", default="tiny")
    args = parser.parse_args()
    sft = load_config(args.preset).sft
    _, held_out = study_split(load_sft_samples(args.samples), sft.val_fraction, sft.seed)
    decisions = lm_decisions(held_out, frontier_targets=True)
    if not decisions:
        raise SystemExit(f"{args.samples}: no held-out frontier decisions")
    nearest, random_pick = [], []
    for sample in decisions:
        frontiers = np.flatnonzero(np.asarray(sample.scene.kinds) == FRONTIER)
        xz = np.asarray(sample.scene.positions)[frontiers][:, [0, 2]]
        agent = np.asarray(sample.agent.position)[[0, 2]]
        nearest.append(int(frontiers[np.argmin(np.linalg.norm(xz - agent, axis=1))]) == sample.target_index)
        random_pick.append(1.0 / len(frontiers))
    print(json.dumps({
        "held_out_frontier_decisions": len(decisions),
        "frontiers_per_decision_mean": float(np.mean([1.0 / p for p in random_pick])),
        "random_frontier_is_target": float(np.mean(random_pick)),
        "nearest_frontier_is_target": float(np.mean(nearest)),
    }, indent=2))  # fmt: skip


if __name__ == "__main__":
    main()
