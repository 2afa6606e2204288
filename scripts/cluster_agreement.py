"""The paper's C5 as numbers for one trained SoftNav point: do entity tokens keep their clusters
through the projector, and does Text-Hint's serialisation lose them?

K-means on the raw scene tokens, on the same tokens through the point's projector, and on their
Text-Hint lines (mean input embedding of the line's tokens); the adjusted Rand index of each
against the raw tokens' clusters, at several k. A freshly initialised projector of the same shape
is the reference for what training did to the clusters. The entities are those of the learning study's
held-out homes (the pool's split by scene), so neither the projector nor the encoder trained on them.
The report's UMAP figure gives the same number at its one k (`softnav.evaluate.cluster_agreement`).

Run: python scripts/cluster_agreement.py POINT_DIR SAMPLES_DIR [--preset tiny] [--k 4 8 16] [--seeds 3]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from softnav.config import load_config
from softnav.evaluate.cluster_agreement import cluster_agreement, entity_representations
from softnav.pipeline.learning_study import study_split
from softnav.teacher.sft_samples import load_sft_samples


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("point", type=Path, help="a study point or SFT output (holds policy/final)")
    parser.add_argument("samples", type=Path, help="its SFT sample pool (softnav train sft-samples --out)")
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--k", type=int, nargs="+", default=[4, 8, 16])
    parser.add_argument("--seeds", type=int, default=3, help="K-means seeds per k (mean and range reported)")
    args = parser.parse_args()
    policy_dir = args.point / "policy" / "final"
    if not policy_dir.is_dir():
        raise SystemExit(f"{args.point}: no policy/final (expected a finished study point or SFT output)")
    sft = load_config(args.preset).sft
    _, held_out = study_split(load_sft_samples(args.samples), sft.val_fraction, sft.seed)
    views = entity_representations(policy_dir, held_out, untrained_seed=0)
    others = {name: views[name] for name in ("projected", "projected_untrained", "serialised")}
    rows = {}
    for k in args.k:
        runs = [cluster_agreement(views["raw"], others, k=k, seed=seed)[1] for seed in range(args.seeds)]
        rows[str(k)] = {
            name: {"mean": float(np.mean([r[name] for r in runs])), "min": float(min(r[name] for r in runs)),
                   "max": float(max(r[name] for r in runs))}
            for name in others
        }  # fmt: skip
    print(json.dumps({
        "point": str(args.point), "held_out_homes": sorted({s.scene_id for s in held_out}),
        "entities": len(views["raw"]), "decisions": len(held_out),
        "dims": {name: int(v.shape[1]) for name, v in views.items()},
        "adjusted_rand_index_vs_raw": rows,
    }, indent=2))  # fmt: skip


if __name__ == "__main__":
    main()
