"""How lifelong sub-tasks that follow a STOP end: how many end at once (within a few steps, without
moving) and how many succeed, per result file of a multi-goal run (GOAT, SG3D).

A sub-task whose step count is below the per-sub-task budget (`sim.max_steps`) ended with the
agent's STOP; the next one starts where it stopped, on the same map. An agent that finds nothing to
do there (no frontier, no object accepted) rescues twice and stops in place: 2 x 12 look-around turns
and the STOP, 25 steps, 0 m.

Run: python scripts/subtasks_after_stop.py FILE.jsonl [FILE.jsonl ...] [--within 25] [--preset tiny]
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

from softnav.config import load_config
from softnav.evaluate.results import read_results_file


def count(path: Path, budget: int, within: int) -> tuple[int, int, int]:
    """(sub-tasks after a STOP, of them ended within `within` steps at 0 m, of them succeeded)."""
    after = at_once = succeeded = 0
    for record in read_results_file(path).records:
        subtasks = (record.get("extra") or {}).get("subtasks") or []
        for previous, subtask in itertools.pairwise(subtasks):
            if previous["steps"] >= budget:  # the budget ended it, not a STOP
                continue
            after += 1
            at_once += int(subtask["steps"] <= within and subtask["path_length"] == 0.0)
            succeeded += int(subtask["success"] > 0)
    return after, at_once, succeeded


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", type=Path)
    parser.add_argument("--within", type=int, default=25, help="steps (default: two look-arounds and the STOP)")
    parser.add_argument("--preset", default="tiny")
    args = parser.parse_args()
    budget = load_config(args.preset, [], seed=0).sim.max_steps
    print(f"| file | after a STOP | ended within {args.within} steps at 0 m | succeeded |\n|---|---:|---:|---:|")
    for path in args.files:
        after, at_once, succeeded = count(path, budget, args.within)
        print(f"| {path} | {after} | {at_once} | {succeeded} |")


if __name__ == "__main__":
    main()
