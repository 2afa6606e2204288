"""Give a trained encoder name exemplars (unless --cosine), name looks (--looks) and rival names (--rivals).

`softnav train encoder` fits them at the end of training (`train.encoder.calibrate_naming`, with
`encoder_training.name_exemplars`, `.name_looks` and `.rival_names`); the weights do not depend on
them. This runs the same function on the same training and held-out homes of an older run:
exemplars, then the looks' weight, the seen-name bias, the stop rule for names outside training
and the held-out zero-shot figures chosen again with them. It writes a new encoder directory
(weights copied), so that result lines of the old one keep their identity, and prints what it chose.

Usage: python scripts/fit_name_exemplars.py RUN OUT [--cosine] [--looks] [--rivals]   (RUN as given to
       `softnav train encoder --out`: RUN/encoder and RUN/decisions/train; OUT: the new encoder directory)
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import torch

from softnav.encoders.config import EncoderTrainConfig
from softnav.encoders.scene import SceneEncoder
from softnav.train.encoder import SUMMARY_NAME, calibrate_naming, trained_split


def main(run: Path, out: Path, exemplars: bool, looks: bool, rivals: bool) -> None:
    if out.exists():
        raise SystemExit(f"{out} exists; pass a new directory")
    try:
        summary, train, val = trained_split(run)
    except ValueError as err:
        raise SystemExit(str(err)) from None
    model = SceneEncoder.from_pretrained(run / "encoder")
    cfg = EncoderTrainConfig(name_exemplars=exemplars, name_looks=looks, rival_names=rivals)
    naming = calibrate_naming(model, train, val, summary["train_vocab"], cfg, summary["seed"])
    if not naming["held_out_names_zero_shot"]:
        raise SystemExit(f"{run}: the held-out homes hold no name outside training to choose on")
    shutil.copytree(run / "encoder", out)
    model.save_pretrained(out)
    summary |= naming
    (out / SUMMARY_NAME).write_text(json.dumps(summary, indent=1))
    chosen = ("name_exemplars", "name_looks", "seen_name_bias", "novel_name_stop")
    print(json.dumps({k: naming[k].get("chosen", naming[k]) for k in chosen}, indent=1))
    zero_shot = naming["held_out_names_zero_shot"]
    print(json.dumps({k: round(v, 3) for k, v in zero_shot.items() if "open_vocab" in k or "grounding" in k}, indent=1))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--cosine", action="store_true", help="keep naming by the cosine: no exemplars")
    parser.add_argument("--looks", action="store_true", help="fit name looks too (encoders/looks.py)")
    parser.add_argument("--rivals", action="store_true", help="let background names rival a novel goal's name")
    args = parser.parse_args()
    torch.set_num_threads(2)
    main(args.run, args.out, not args.cosine, args.looks, args.rivals)
