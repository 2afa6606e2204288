"""Calibrate the decision threshold of an encoder trained before calibration existed, and record
the category names it was trained on (`vocabulary.json`, what the naming gate needs).

`softnav train encoder` now does both at the end of training; this applies the same function
(`train.encoder.calibrate_encoder`) to the same held-out train homes of an older checkpoint, and
takes the vocabulary from the same training part of its decision lists, leaving its weights
untouched; the calibration is recorded in its train_summary.json.

Usage: python scripts/calibrate_encoder.py DIR [FBETA]   (DIR as given to `softnav train encoder --out`;
       FBETA defaults to encoder_training.decision_fbeta)
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

from softnav.encoders.config import EncoderTrainConfig
from softnav.encoders.scene import SceneEncoder
from softnav.train.encoder import SUMMARY_NAME, calibrate_encoder, held_out_split, vocabulary


def main(root: Path, fbeta: float | None = None) -> None:
    encoder_dir = root / "encoder"
    cfg = EncoderTrainConfig()
    try:
        summary, train, val = held_out_split(root)
    except ValueError as err:
        raise SystemExit(str(err)) from None
    model = SceneEncoder.from_pretrained(encoder_dir)
    calibration = calibrate_encoder(model, val, cfg.decision_fbeta if fbeta is None else fbeta)
    model.vocabulary = vocabulary(train)
    model.save_pretrained(encoder_dir)
    summary["decision_calibration"] = calibration
    (encoder_dir / SUMMARY_NAME).write_text(json.dumps(summary, indent=1))
    print(json.dumps(calibration))


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        raise SystemExit(__doc__)
    torch.set_num_threads(1)
    main(Path(sys.argv[1]), float(sys.argv[2]) if len(sys.argv) == 3 else None)
