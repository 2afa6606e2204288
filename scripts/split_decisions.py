"""Does a point's learned frontier choice carry over to a validation split's homes?

The learning study scores its points on held-out *train* homes. This collects the SFT teacher's
decisions in its successful episodes of another split (the same episodes that `softnav eval
--split SPLIT --episodes N` plays, the teacher as configured: pass the pool's `--set`s) and scores
each finished point on them, as the study scores its held-out decisions. It measures; it chooses
nothing, and the decisions never train anything.

Usage: python scripts/split_decisions.py SPLIT EPISODES ENCODER SAMPLES_OUT OUT.json POINT [POINT ...]
       [--workers N] [--set key=value ...] [--tenths argmax|mean]
  e.g. python scripts/split_decisions.py val_seen 120 runs/encoder-tiny-350-names runs/study/decisions-val_seen \
       docs/results/learning-study/frontier-decision/val/decisions-val_seen.json \
       runs/study/points/softnav-frontiers-n1161 runs/study/points/softnav-frontiers-n4800 \
       --workers 2 --set eval.exhausted=rescue
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from softnav.config import load_config
from softnav.persistence import write_durable, write_json
from softnav.pipeline.learning_study import compare_decision_errors, compare_decisions, score_point_on
from softnav.policy.agents import resolve_encoder_dir
from softnav.policy.config import TENTHS_RULES
from softnav.sim.benchmark import default_data_dir, ensure_benchmark, load_episodes
from softnav.teacher.collect_sft import collect_sft_samples
from softnav.teacher.sft_samples import load_sft_samples


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("split")
    parser.add_argument("episodes", type=int)
    parser.add_argument("encoder", type=Path)
    parser.add_argument("samples_out", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("points", type=Path, nargs="+")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--set", dest="sets", action="append", default=[])
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--tenths", choices=TENTHS_RULES, help="Decode with this rule (default: each point's own).")
    args = parser.parse_args()
    if args.split == "train":
        parser.error("split train: the study's own held-out decisions already score train homes")
    cfg = load_config(args.preset, args.sets, seed=0)
    data_dir = ensure_benchmark(default_data_dir(cfg), cfg)
    available = len(load_episodes(data_dir, args.split))
    if not 0 < args.episodes <= available:
        parser.error(f"EPISODES {args.episodes}: expected 1 to {available} (split {args.split}'s episodes)")
    collect_sft_samples(
        cfg, args.preset, args.sets, data_dir, resolve_encoder_dir(args.encoder, "ENCODER"), args.samples_out,
        target_samples=0, workers=args.workers, episodes=args.episodes, split=args.split,
    )  # fmt: skip
    result = {
        "split": args.split,
        "episodes": args.episodes,
        "teacher_successful_episodes": len({s.episode_id for s in load_sft_samples(args.samples_out)}),
        "teacher_sets": args.sets,
        "points": {},
    }
    for point in args.points:
        scores, lines = score_point_on(point, args.samples_out, tenths=args.tenths)
        result["points"][point.name] = scores
        text = "".join(json.dumps(x) + "\n" for x in lines)
        write_durable(args.out.with_name(f"{args.out.stem}-{point.name}.jsonl"), text.encode())
        g = scores["grammar"]
        print(
            f"{point.name}: {g['n']} decisions, target = teacher's {g['nearest_entity_is_target']:.3f},"
            f" top 3 {g['nearest_entity_in_teacher_top3']:.3f}, median error {g['coordinate_error_median']:.2f} m"
        )
    result["compared_with_first"] = compare_with_first(args.out, [p.name for p in args.points])
    write_json(args.out, result)


def compare_with_first(out: Path, names: list[str]) -> dict[str, dict]:
    """Each later point against the first on the same decisions: paired bootstraps of target =
    teacher's and of the teacher's top 3, and of the median error (the study's `compare_points`
    and `compare_point_errors`)."""
    lines = {n: [json.loads(x) for x in out.with_name(f"{out.stem}-{n}.jsonl").read_text().splitlines()] for n in names}
    compared = {}
    for name in names[1:]:
        a, b = lines[names[0]], lines[name]
        c = compare_decisions(a, b, names[0], name)
        m = compare_decision_errors(a, b, names[0], name)
        if m is None:  # the grammar always parses, so every decision has an error
            raise RuntimeError(f"{name}: a decision line without its error")
        compared[name] = {
            "against": names[0],
            **{
                k: {"delta": v.delta, "delta_ci": list(v.delta_ci), "p_b_better": v.p_value}
                for k, v in c.metrics.items()
            },
            "median_error": {"delta": m.delta, "delta_ci": list(m.delta_ci), "p_b_lower": m.p_b_lower},
        }
        sr = c.metrics["sr"]
        print(f"{name} vs {names[0]}: target = teacher's {sr.delta:+.3f} (p {sr.p_value:.4f}),"
              f" median error {m.delta:+.2f} m (p {m.p_b_lower:.4f})")  # fmt: skip
    return compared


if __name__ == "__main__":
    main()
