"""Markdown table of `softnav probe --out` files side by side (docs/results-soft-tokens.md).

Usage: python scripts/probe_table.py NAME=probe.json [NAME=probe.json ...]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROWS = (("raw", "scene tokens"), ("projected", "projected (soft) tokens"), ("mean", "fit homes' mean (reference)"),
        ("raw_egocentric", "scene tokens → (right, forward) from the agent"))  # fmt: skip


def main(args: list[str]) -> None:
    if not args or any("=" not in a for a in args):
        raise SystemExit(__doc__)
    runs = [(name, json.loads(Path(path).read_text())) for name, path in (a.split("=", 1) for a in args)]
    print("| entities | read-out of | " + " | ".join(f"{name}: R² / median / p90 (m)" for name, _ in runs) + " |")
    print("|---|---|" + "---:|" * len(runs))
    for kind in ("object", "frontier"):
        for key, label in ROWS:
            cells = []
            for _, data in runs:
                r = data["probe"][kind].get(key)
                cells.append(
                    "—" if r is None else f"{r['r2']:.3f} / {r['median_error_m']:.2f} / {r['p90_error_m']:.2f}"
                )
            print(f"| {kind} | {label} | " + " | ".join(cells) + " |")
    first = runs[0][1]
    n = {kind: first["probe"][kind]["raw"]["n"] for kind in ("object", "frontier")}
    print(
        f"\nFit on {first['fit_decisions']} decisions of {len(first['fit_homes'])} train homes, scored on"
        f" {first['held_out_decisions']} decisions ({n['object']} objects, {n['frontier']} frontiers) of the"
        f" {len(first['held_out_homes'])} held-out train homes {', '.join(first['held_out_homes'])};"
        f" projector: {first['projector']}."
    )


if __name__ == "__main__":
    main(sys.argv[1:])
