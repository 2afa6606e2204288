"""How a run's episodes ended: successes, wrong STOPs (a STOP away from the goal) and timeouts (no
STOP within the step budget), per results file; the counts the open-vocabulary study quotes.

Run: python scripts/outcomes.py RESULTS.jsonl [RESULTS.jsonl ...]
"""

from __future__ import annotations

import sys

from softnav.evaluate.results import read_results


def outcomes(path: str) -> tuple[int, int, int, int]:
    """(episodes, successes, wrong STOPs, timeouts) of one results file."""
    records = read_results(path)
    success = sum(float(r["success"]) > 0 for r in records)
    wrong_stop = sum(bool(r["stop_called"]) and not float(r["success"]) > 0 for r in records)
    return len(records), success, wrong_stop, sum(not r["stop_called"] for r in records)


def main(paths: list[str]) -> None:
    print("| results file | episodes | successes | wrong STOPs | timeouts |")
    print("|---|---:|---:|---:|---:|")
    for path in paths:
        print(f"| {path} | " + " | ".join(str(n) for n in outcomes(path)) + " |")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        raise SystemExit(__doc__)
    main(sys.argv[1:])
