"""Two GOAT runs on the same episodes, compared on the sub-tasks of one goal type.

`softnav compare` pairs whole episodes (partial success); this pairs the sub-tasks of one goal
type (object, description or image) and resamples whole episodes, since the sub-tasks of one
lifelong episode share a map and are not independent. It also checks that the sub-tasks before
the first of that type are the same in both runs (the runs differ only from there on).

    python scripts/goal_type_compare.py A.jsonl B.jsonl --goal-type image
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from softnav.evaluate.multigoal_tables import subtasks
from softnav.evaluate.results import read_results
from softnav.evaluate.stats import paired_ratio_bootstrap


def subtasks_by_episode(path: Path) -> dict[str, list[dict]]:
    try:
        return {record["episode_id"]: subtasks(record) for record in read_results(path)}
    except ValueError as err:
        raise SystemExit(f"{path}: {err}") from None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("a", type=Path)
    parser.add_argument("b", type=Path)
    parser.add_argument("--goal-type", default="image", choices=("object", "description", "image"))
    parser.add_argument("--resamples", type=int, default=10_000)
    args = parser.parse_args()
    a, b = subtasks_by_episode(args.a), subtasks_by_episode(args.b)
    if set(a) != set(b):
        raise SystemExit(f"the runs cover different episodes ({len(set(a) ^ set(b))} differ)")
    ids = sorted(a)
    same = before = 0
    counts = []  # per episode: successes in A, successes in B, sub-tasks of the type
    for episode in ids:
        if [s["goal_type"] for s in a[episode]] != [s["goal_type"] for s in b[episode]]:
            raise SystemExit(f"episode {episode!r}: the runs' sub-tasks differ")
        for sa, sb in zip(a[episode], b[episode], strict=True):
            if sa["goal_type"] == args.goal_type:
                break
            before += 1
            same += sa["success"] == sb["success"] and sa["steps"] == sb["steps"]
        of_type = [(sa, sb) for sa, sb in zip(a[episode], b[episode], strict=True) if sa["goal_type"] == args.goal_type]
        counts.append([sum(x["success"] for x, _ in of_type), sum(y["success"] for _, y in of_type), len(of_type)])
    table = np.asarray(counts, dtype=np.float64)
    if table[:, 2].sum() == 0:
        raise SystemExit(f"no {args.goal_type} sub-tasks in these runs")
    result = paired_ratio_bootstrap(table[:, 0], table[:, 1], table[:, 2], resamples=args.resamples)
    summary = {
        "goal_type": args.goal_type,
        "episodes": result.clusters,
        "subtasks": result.trials,
        "sr_a": result.rate_a,
        "sr_b": result.rate_b,
        "delta_b_minus_a": result.delta,
        "ci95": list(result.delta_ci),
        "p_b_better": result.p_b_better,
        "p_a_better": result.p_a_better,
        "identical_subtasks_before_the_first_of_the_type": f"{same} of {before}",
    }
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
