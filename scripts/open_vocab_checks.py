"""Cheap checks, on held-out train homes and names only, of what re-scoring a trained encoder's
open-vocabulary and grounding outputs can reach for names it never trained on (no retraining).

1. Generalised top-1 of novel objects under calibrated stacking, at the chosen bias and at its
   limit (a bias so large that no trained name wins: the classic top-1), for the encoder's own
   name scores, for name embeddings centred on the training names' mean, and for a ridge re-map of
   the objects' open-vocabulary embeddings onto their names' embeddings, fitted on trained-name
   objects of the training homes.
2. Grounding top-1 of a held-out-name goal in view (the real and relabelled decisions that
   `train.stop_calibration` chooses on) when the grounding reads the text cosine with another
   scale than the learned one.

Usage: python scripts/open_vocab_checks.py RUN [--json OUT]   (RUN: encoder/ and decisions/train)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from softnav.encoders.scene import SceneEncoder
from softnav.teacher.decision_lists import DecisionRecord
from softnav.train.encoder import batched_outputs, choose_seen_bias, object_texts, trained_split
from softnav.train.stop_calibration import goal_mask, novel_goal_decisions

TEXT_SCALES = (0.0, 2.0, 4.0, 8.0, 15.0, 20.0, 30.0)


def object_embeddings(model: SceneEncoder, records: list[DecisionRecord]) -> tuple[np.ndarray, list[str]]:
    """Every labelled object's open-vocabulary embedding and its label."""
    return object_texts(model, records, {c for r in records for c in r.object_categories if c}, batch_size=64)


def stacking(logits: np.ndarray, labels: np.ndarray, seen: np.ndarray) -> dict[str, float]:
    """Seen and novel top-1 at the bias with the best harmonic mean (`choose_seen_bias`), and novel
    top-1 at the limit."""
    choice = choose_seen_bias(logits, labels, seen)
    novel = ~seen[labels]
    classic = float((np.where(seen[None, :], -np.inf, logits).argmax(1) == labels)[novel].mean())
    return {
        "bias": choice["seen_name_bias"], "seen_top1": choice["seen_top1"],
        "novel_top1": choice["novel_top1"], "novel_top1_limit": classic,
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(1)
    try:
        summary, train, val = trained_split(args.run)
    except ValueError as err:
        raise SystemExit(str(err)) from None
    model = SceneEncoder.from_pretrained(args.run / "encoder").eval()
    train_vocab, names = summary["train_vocab"], summary["eval_vocab"]
    scale = float(model.logit_scale.detach().exp().clamp(max=100.0))
    embed = model.text_encoder.encode(names).numpy()
    index = {n: i for i, n in enumerate(names)}
    seen = np.array([n in set(train_vocab) for n in names])
    x_val, y_val = object_embeddings(model, val)
    labels = np.array([index[n] for n in y_val])

    def unit(a: np.ndarray) -> np.ndarray:
        return a / np.linalg.norm(a, axis=1, keepdims=True)

    report: dict[str, dict] = {"open_vocab": {}}
    report["open_vocab"]["encoder"] = stacking(scale * x_val @ unit(embed).T, labels, seen)
    centred = unit(embed - embed[seen].mean(0))
    report["open_vocab"]["centred_names"] = stacking(scale * x_val @ centred.T, labels, seen)
    x_train, y_train = object_embeddings(model, train[::2])
    target = np.stack([embed[index[n]] for n in y_train])
    for ridge in (0.1, 1.0, 10.0):
        w = np.linalg.solve(x_train.T @ x_train + ridge * np.eye(x_train.shape[1]), x_train.T @ target)
        remapped = scale * unit(x_val @ w) @ unit(embed).T
        report["open_vocab"][f"ridge_remap_{ridge:g}"] = stacking(remapped, labels, seen)
    report["open_vocab"]["n_objects"] = {"seen": int(seen[labels].sum()), "novel": int((~seen[labels]).sum())}

    decisions, _ = novel_goal_decisions(val, train_vocab, summary["seed"])
    in_view = [r for r in decisions if goal_mask(r).any()]
    rows = []
    with torch.no_grad():
        for chunk, out in batched_outputs(model, in_view, 64):
            text = model.text_features([r.instruction for r in chunk])
            cosine = (out.object_text * text.pooled[:, None, :]).sum(-1)
            own = out.grounding_logits - model.ground_text_scale * cosine
            for i, r in enumerate(chunk):
                n = len(r.object_categories)
                rows.append((own[i, :n].float().numpy(), cosine[i, :n].float().numpy(), goal_mask(r)))
    learned = float(model.ground_text_scale.detach())
    report["grounding_text_scale"] = {
        f"{a:g}": float(np.mean([goal[np.argmax(h + a * c)] for h, c, goal in rows])) for a in (*TEXT_SCALES, learned)
    }
    report["grounding_text_scale"]["learned"] = learned
    report["grounding_text_scale"]["n"] = len(rows)
    text = json.dumps(report, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")


if __name__ == "__main__":
    main()
