"""Zero-shot figures of a trained encoder on labelled decision lists of validation homes.

`softnav train encoder --zero-shot` measures its own encoder; this measures any encoder (an older
one, say) on decision lists collected there, with the same function (`zero_shot_metrics`), so two
encoders are compared on the same decisions. The lists are never trained on.

With `--val-seen-candidates` the generalised protocol ranks a novel object against the 42 val_seen
names and the split's names only (the candidate set of an encoder trained on val_seen names), so
encoders trained on different vocabularies are scored against the same rivals.

Run: python scripts/zero_shot.py RUN_DIR DATA_DIR DECISIONS_DIR [DECISIONS_DIR ...] [--json OUT]
    [--val-seen-candidates]
(RUN_DIR holds encoder/; each DECISIONS_DIR is named for its split, e.g. .../decisions/val_unseen)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from softnav.checkpoint_parts import ENCODER_DIR
from softnav.policy.agents import load_frozen_encoder
from softnav.sim.task import OBJECT_GOAL
from softnav.sim.vocabulary import goal_categories
from softnav.teacher.decision_lists import load_decision_lists, with_episode_frames
from softnav.train.encoder import SUMMARY_NAME, zero_shot_metrics


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("data_dir", type=Path)
    parser.add_argument("decisions", type=Path, nargs="+")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--val-seen-candidates", action="store_true")
    args = parser.parse_args()
    model = load_frozen_encoder(args.run_dir)
    train_vocab = json.loads((args.run_dir / ENCODER_DIR / SUMMARY_NAME).read_text())["train_vocab"]
    if args.val_seen_candidates:
        train_vocab = [n for n in goal_categories("val_seen") if n in set(train_vocab)]
    report = {}
    for directory in args.decisions:
        split = directory.name
        records = load_decision_lists(directory).records
        if model.episode_positions:
            records = with_episode_frames(records, OBJECT_GOAL.episode_frames(args.data_dir, split))
        report[split] = zero_shot_metrics(model, records, train_vocab)
    text = json.dumps(report, indent=1, sort_keys=True)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")


if __name__ == "__main__":
    main()
