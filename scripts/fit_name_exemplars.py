"""Give an encoder trained before name exemplars existed its exemplars, without retraining.

`softnav train encoder` now fits them at the end of training (`train.encoder.calibrate_naming`,
with `encoder_training.name_exemplars`); the weights do not depend on them. This runs the same
function on the same training and held-out homes of an older run: exemplars, then the seen-name
bias, the stop rule for names outside training and the held-out zero-shot figures chosen again
with them. It writes a new encoder directory (weights copied), so that result lines of the old one
keep their identity, and prints the grid it chose from.

Usage: python scripts/fit_name_exemplars.py RUN OUT   (RUN as given to `softnav train encoder --out`:
       RUN/encoder and RUN/decisions/train; OUT: the new encoder directory)
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import torch

from softnav.encoders.config import EncoderTrainConfig
from softnav.encoders.scene import SceneEncoder
from softnav.train.encoder import SUMMARY_NAME, calibrate_naming, held_out_split, without_names


def main(run: Path, out: Path) -> None:
    if out.exists():
        raise SystemExit(f"{out} exists; pass a new directory")
    try:
        summary, train, val = held_out_split(run)
    except ValueError as err:
        raise SystemExit(str(err)) from None
    model = SceneEncoder.from_pretrained(run / "encoder")
    naming = calibrate_naming(model, without_names(train, summary["held_out_names"]), val, summary["train_vocab"],
                              EncoderTrainConfig(name_exemplars=True), summary["seed"])  # fmt: skip
    if not naming["name_exemplars"]:
        raise SystemExit(f"{run}: the held-out homes hold no name outside training to choose exemplars on")
    shutil.copytree(run / "encoder", out)
    model.save_pretrained(out)
    summary |= naming
    (out / SUMMARY_NAME).write_text(json.dumps(summary, indent=1))
    print(json.dumps({k: naming[k] for k in ("name_exemplars", "seen_name_bias", "novel_name_stop")}, indent=1))
    zero_shot = naming["held_out_names_zero_shot"]
    print(json.dumps({k: round(v, 3) for k, v in zero_shot.items() if "open_vocab" in k or "grounding" in k}, indent=1))


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    torch.set_num_threads(2)
    main(Path(sys.argv[1]), Path(sys.argv[2]))
