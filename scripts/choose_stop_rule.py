"""Choose the encoder agents' stop rule on held-out *train* homes, never on a validation split.

Runs the 3d-policy on train-split episodes of the homes the encoder was validated on (its
train_summary.json names them: the encoder never trained on any decision there), once per
candidate `eval.naming_threshold`, and prints SR / SPL per candidate; the result lines go to
OUT/naming-<t>.jsonl (resumable, like every evaluation).

Usage: python scripts/choose_stop_rule.py ENCODER_DIR OUT [--per-home N] [--candidates 0,0.5]
       (ENCODER_DIR as given to `softnav train encoder --out`; the tiny preset's default benchmark)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from softnav.config import load_config
from softnav.evaluate.evaluation import EvalJob, PlannedEval, evaluate_jobs
from softnav.evaluate.results import read_results
from softnav.evaluate.tables import summarize
from softnav.sim.benchmark import default_data_dir, ensure_benchmark, load_episodes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("encoder_dir", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--per-home", type=int, default=5)
    parser.add_argument("--candidates", default="0,0.5")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    summary = json.loads((args.encoder_dir / "encoder" / "train_summary.json").read_text())
    held_out = set(summary["val_scenes"])
    cfg = load_config("tiny")
    data_dir = default_data_dir(cfg).resolve()
    ensure_benchmark(data_dir, cfg)
    per_home: dict[str, list[str]] = {}
    for episode in load_episodes(data_dir, "train"):
        if episode.scene_id in held_out:
            per_home.setdefault(episode.scene_id, []).append(episode.episode_id)
    ids = tuple(eid for scene in sorted(per_home) for eid in per_home[scene][: args.per_home])
    plans = []
    for value in (float(v) for v in args.candidates.split(",")):
        overrides = (f"eval.naming_threshold={value}",)
        job = EvalJob("tiny", overrides, str(data_dir), "train", "3d-policy", cfg.seed, args.workers,
                      str(args.encoder_dir.resolve()))  # fmt: skip
        plans.append(PlannedEval(job, ids, args.out / f"naming-{value:g}.jsonl"))
    evaluate_jobs(plans)
    for plan in plans:
        row = summarize(read_results(plan.out), by=())[0]
        print(f"{plan.job.overrides[0]}: SR {100 * row.sr:.1f}  SPL {100 * row.spl:.1f}  ({len(ids)} episodes)")


if __name__ == "__main__":
    main()
