"""Does the held-out stop rule for novel names predict navigation on the novel splits?

For each encoder run of the open-vocabulary study, the F1 of its stop rule for goal names outside
training, chosen and measured on held-out *train* homes and names (`novel_name_stop.fbeta` of its
training summary or calibration report), against the 3d-policy's SR on `val_seen_synonyms` and
`val_unseen` (120 episodes each, recomputed from the result lines). One figure, and the table.

Run: python scripts/stop_f1_vs_sr.py [--figure OUT.png]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from softnav.evaluate.results import read_results
from softnav.evaluate.tables import summarize

ROOT = Path("docs/results/open-vocabulary")
SPLITS = ("val_seen_synonyms", "val_unseen")
# encoder run -> (file holding its novel-name stop rule, folder of its 3d-policy lines): the other
# machine's run, then every run of `exemplars/` (train-seedN, train-seedN-exemplars)
OTHER_MACHINE = ("350-names-novel-name-stop/encoder/novel_name_stop.json", "350-names-novel-name-stop/best-object")


def runs() -> dict[str, tuple[str, str]]:
    found = {"other machine": OTHER_MACHINE}
    for folder in sorted((ROOT / "exemplars").glob("train-seed*")):
        seed, _, tag = folder.name.removeprefix("train-seed").partition("-")
        found[f"seed {seed}" + (f", {tag}" if tag else "")] = (
            f"exemplars/{folder.name}/encoder/train_summary.json",
            f"exemplars/{folder.name}",
        )
    return found


def success_rate(path: Path) -> float:
    (row,) = summarize(read_results(path))  # one agent, one split per file
    return 100.0 * row.sr


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--figure", type=Path)
    args = parser.parse_args()
    rows = []
    for name, (stop_file, lines) in runs().items():
        f1 = json.loads((ROOT / stop_file).read_text())["novel_name_stop"]["fbeta"]
        rates = {s: success_rate(ROOT / lines / f"3d-policy-{s}.jsonl") for s in SPLITS}
        rows.append((name, f1, rates))
    print("| encoder run | held-out novel-name stop F1 | " + " | ".join(f"{s} SR" for s in SPLITS) + " |")
    print("|---|---:|" + "---:|" * len(SPLITS))
    for name, f1, rates in sorted(rows, key=lambda r: -r[1]):
        print(f"| {name} | {f1:.3f} | " + " | ".join(f"{rates[s]:.1f}" for s in SPLITS) + " |")
    if args.figure:
        fig, ax = plt.subplots(figsize=(5.5, 3.8))
        for split, marker in zip(SPLITS, ("o", "s"), strict=True):
            ax.scatter([r[1] for r in rows], [r[2][split] for r in rows], marker=marker, label=split)
        for name, f1, rates in rows:
            ax.annotate(name, (f1, rates["val_unseen"]), textcoords="offset points", xytext=(4, -10), fontsize=7)
        f1s = [r[1] for r in rows]
        ax.set_xlim(min(f1s) - 0.005, max(f1s) + 0.025)  # room for the labels
        ax.set_xlabel("stop rule for novel names: F1 on held-out train names")
        ax.set_ylabel("3d-policy SR (%), 120 episodes")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(args.figure, dpi=130)


if __name__ == "__main__":
    main()
