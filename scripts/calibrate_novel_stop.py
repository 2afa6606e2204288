"""Add the stop rule for goal names outside training to an encoder trained before it existed.

`softnav train encoder` now chooses it at the end of training (`train.stop_calibration`); this
applies the same function to the same held-out train homes and names of an older checkpoint and
writes the result as a new checkpoint directory (weights copied, calibration extended), so that
result lines of the old checkpoint keep their identity. It also prints why the trained names' rule
rarely stops for such a goal: on the real held-out decisions whose goal is a held-out name, how
often each of its two conditions holds.

Usage: python scripts/calibrate_novel_stop.py RUN OUT   (RUN as given to `softnav train encoder --out`:
       RUN/encoder and RUN/decisions/train; OUT: the new encoder directory)
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import torch

from softnav.encoders.config import EncoderTrainConfig
from softnav.encoders.scene import SceneEncoder
from softnav.train.encoder import SUMMARY_NAME, held_out_split
from softnav.train.stop_calibration import best_objects, calibrate_novel_name_stop, novel_goal_decisions, stop_readouts


def _quantiles(values: np.ndarray) -> list[float]:
    return [round(float(v), 3) for v in np.quantile(values, [0.1, 0.25, 0.5, 0.75, 0.9])] if len(values) else []


def diagnosis(model: SceneEncoder, val: list, train_vocab: list[str], seed: int) -> dict[str, dict]:
    """Held-out decisions with a trained-name goal, with a novel-name goal, and the relabelled ones
    with a novel-name goal: how often the trained names' rule (decision > threshold, best grounding
    >= 0.5) holds, with and without the goal in view."""
    known = set(train_vocab)
    relabelled = [r for r in novel_goal_decisions(val, train_vocab, seed)[0] if "relabelled_from" in r.extra]
    out: dict[str, dict] = {}
    for tag, records in (("trained_name_goal", [r for r in val if r.category in known]),
                         ("novel_name_goal", [r for r in val if r.category not in known]),
                         ("novel_name_goal_relabelled", relabelled)):  # fmt: skip
        if not records:
            continue
        x = stop_readouts(model, records)
        top_probs, top_is_goal = best_objects(x, 0.0)
        for view, mask in (("goal_in_view", x["goal_in_view"]), ("goal_not_in_view", ~x["goal_in_view"])):
            if not mask.any():
                continue
            dec, top = x["decision_logits"][mask] > model.decision_threshold, top_probs[mask] >= 0.5
            out[f"{tag}/{view}"] = {
                "n": int(mask.sum()), "decision_above": float(dec.mean()), "grounding_at_least_0.5": float(top.mean()),
                "both": float((dec & top).mean()), "best_object_is_goal": float(top_is_goal[mask].mean()),
                "decision_logit_quantiles_10_25_50_75_90": _quantiles(x["decision_logits"][mask]),
                "best_grounding_quantiles_10_25_50_75_90": _quantiles(top_probs[mask]),
            }  # fmt: skip
    return out


def main(run: Path, out: Path) -> None:
    encoder_dir = run / "encoder"
    cfg = EncoderTrainConfig()
    try:
        summary, _, val = held_out_split(run)
    except ValueError as err:
        raise SystemExit(str(err)) from None
    model = SceneEncoder.from_pretrained(encoder_dir)
    report = {"decision_threshold": model.decision_threshold,
              "diagnosis": diagnosis(model, val, summary["train_vocab"], summary["seed"])}  # fmt: skip
    calibration = calibrate_novel_name_stop(model, val, summary["train_vocab"], cfg.decision_fbeta, summary["seed"])
    if not calibration:
        raise SystemExit(f"{run}: no held-out decision has a goal name outside training to calibrate on")
    report["novel_name_stop"] = calibration
    if out.exists():
        raise SystemExit(f"{out} exists; pass a new directory")
    shutil.copytree(encoder_dir, out)
    model.save_pretrained(out)
    summary["novel_name_stop"] = calibration
    (out / SUMMARY_NAME).write_text(json.dumps(summary, indent=1))
    (out / "novel_name_stop.json").write_text(json.dumps(report, indent=1))
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    torch.set_num_threads(1)
    main(Path(sys.argv[1]), Path(sys.argv[2]))
