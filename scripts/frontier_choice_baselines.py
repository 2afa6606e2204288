"""How often a choice without the LM picks the teacher's frontier, on the learning study's held-out
frontier decisions: a uniformly random frontier (its expected agreement) and the frontier nearest
the agent. The chance level that `target = teacher's` of a frontier-only point is read against.
Also SoftNav's guardrail (`decision.ratio`): how often the teacher's frontier lies outside it (the
agent can never take it in an episode) and a random pick among the eligible ones.

The held-out decisions are those `softnav train study` scores with `decision.encoder_stop`: the
pool's split by scene (`sft.val_fraction`, `sft.seed`), the teacher's frontier decisions only.
Distances are on the floor plane (x, z), as the agent's guardrail measures them.

With `--all`, every frontier decision of the directory instead: e.g. the teacher's decisions on a
validation split collected by `scripts/split_decisions.py`.

Run: python scripts/frontier_choice_baselines.py SAMPLES_DIR [--preset tiny] [--all]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from softnav.config import load_config
from softnav.pipeline.learning_study import study_split
from softnav.policy.decision import eligible_waypoints
from softnav.teacher.sft_samples import load_sft_samples
from softnav.train.data import lm_decisions
from softnav.types import FRONTIER


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("samples", type=Path, help="an SFT sample directory (softnav train sft-samples --out)")
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--all", action="store_true", help="every decision of SAMPLES_DIR, not its held-out homes'")
    args = parser.parse_args()
    cfg = load_config(args.preset)
    sft = cfg.sft
    samples = load_sft_samples(args.samples)
    held_out = samples if args.all else study_split(samples, sft.val_fraction, sft.seed)[1]
    decisions = lm_decisions(held_out, frontier_targets=True)
    if not decisions:
        raise SystemExit(f"{args.samples}: no {'' if args.all else 'held-out '}frontier decisions")
    nearest, random_pick, outside, random_eligible, n_eligible = [], [], [], [], []
    for sample in decisions:
        frontiers = np.flatnonzero(np.asarray(sample.scene.kinds) == FRONTIER)
        waypoints = np.asarray(sample.scene.positions)[frontiers]
        xz = waypoints[:, [0, 2]]
        agent = np.asarray(sample.agent.position)
        nearest.append(int(frontiers[np.argmin(np.linalg.norm(xz - agent[[0, 2]], axis=1))]) == sample.target_index)
        random_pick.append(1.0 / len(frontiers))
        eligible = eligible_waypoints(waypoints, agent, cfg.decision.ratio, cfg.decision.ratio_floor)
        target_eligible = bool(eligible[list(frontiers).index(sample.target_index)])
        outside.append(not target_eligible)
        random_eligible.append(target_eligible / eligible.sum())
        n_eligible.append(int(eligible.sum()))
    print(json.dumps({
        "frontier_decisions" if args.all else "held_out_frontier_decisions": len(decisions),
        "frontiers_per_decision_mean": float(np.mean([1.0 / p for p in random_pick])),
        "random_frontier_is_target": float(np.mean(random_pick)),
        "nearest_frontier_is_target": float(np.mean(nearest)),
        "guardrail_ratio": cfg.decision.ratio,
        "target_outside_guardrail": float(np.mean(outside)),
        "eligible_frontiers_per_decision_mean": float(np.mean(n_eligible)),
        "random_eligible_frontier_is_target": float(np.mean(random_eligible)),
    }, indent=2))  # fmt: skip


if __name__ == "__main__":
    main()
