"""How far naming by observed looks gets on held-out train names, next to the encoder's own naming.

The ideal observer (`scripts/zero_shot_ceiling.py`) names novel objects at 0.69 generalised top-1
from their exact looks; the encoder reaches about 0.2 (0.3 with exemplars). This check asks how much
of that a look measured from the agent's own object bank carries (`encoders/looks.py`: median colour
and box size, a novel name's look predicted from its embedding), alone and added to the encoder's
exemplar logits, and what each naming gives the stop rule for names outside training, which is
what navigation reads. No retraining; the encoder's held-out train homes and names only:

* naming: classic top-1 (among the novel names) and generalised top-1 under calibrated stacking
  (bias by `choose_seen_bias` on the same homes), for the looks alone, the exemplars alone (the
  seed-0 run's grid point, shrinkage 0.3, ridge 1) and the two added at each weight of the grid;
* the stop rule: its held-out F1 and goal top-1 (goal in view) at each naming weight
  (`train.stop_calibration`, same decisions and weights) with the encoder's own naming
  probabilities, the exemplars', and the exemplars plus looks at the weight of best harmonic mean.

Usage: python scripts/observed_look_check.py RUN [--json OUT]   (RUN: encoder/ and decisions/train)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from softnav.encoders.exemplars import fit_name_exemplars, fit_temperature
from softnav.encoders.looks import LOOK_ATTRIBUTES, fit_name_looks
from softnav.encoders.scene import SceneEncoder
from softnav.train.encoder import (
    LOOK_WEIGHTS,
    choose_seen_bias,
    labelled_object_looks,
    object_texts,
    top1_hits,
    trained_split,
)
from softnav.train.stop_calibration import (
    NAMING_WEIGHTS,
    best_objects,
    choose_stop_thresholds,
    novel_goal_decisions,
    stop_readouts,
)


def figures(logits: np.ndarray, labels: np.ndarray, seen: np.ndarray) -> dict[str, float]:
    """Classic and calibrated generalised top-1 of novel objects, seen objects' calibrated top-1."""
    novel = ~seen[labels]
    choice = choose_seen_bias(logits, labels, seen.astype(np.float64))
    classic = np.where(seen[None, :], -np.inf, logits).argmax(1) == labels
    hits = top1_hits(logits, labels, seen.astype(np.float64), choice["seen_name_bias"])
    return {
        "classic_top1": float(classic[novel].mean()), "generalised_top1_calibrated": float(hits[novel].mean()),
        "seen_top1_calibrated": float(hits[~novel].mean()), "harmonic": choice["harmonic"],
        "bias": choice["seen_name_bias"], "n_novel": int(novel.sum()), "n_seen": int((~novel).sum()),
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
    train_vocab, names = summary["train_vocab"], summary["eval_vocab"]
    known = set(train_vocab)
    model = SceneEncoder.from_pretrained(args.run / "encoder").eval()
    embed = model.text_encoder.encode(names)
    by_name = dict(zip(names, embed.numpy(), strict=True))
    seen = np.array([n in known for n in names])
    index = {n: i for i, n in enumerate(names)}

    looks = fit_name_looks(*labelled_object_looks(train, train_vocab), by_name)
    val_looks, val_names = labelled_object_looks(val, names)
    labels = np.array([index[n] for n in val_names])
    look_logits = looks.log_likelihoods(torch.from_numpy(val_looks), names, embed).numpy()
    r2 = 1 - looks.residual_var / looks.means.var(0)  # cross-validated, over the trained names
    report: dict[str, object] = {
        "names": {"trained": len(looks.names), "held_out_home_objects": len(val_names)},
        "look_from_name_r2": dict(zip(LOOK_ATTRIBUTES, np.round(r2, 3).tolist(), strict=True)),
        "ridge_strength": looks.ridge_strength,
        "observed_looks": figures(look_logits, labels, seen),
    }
    x_train, y_train = object_texts(model, train, known)
    x_val, y_val = object_texts(model, val, set(names))
    if y_val != val_names:
        raise SystemExit("object_texts and labelled_object_looks disagree on the objects; cannot combine them")
    exemplars = fit_name_exemplars(x_train, y_train, by_name, shrinkage=0.3, ridge_strength=1.0)
    rows = [i for i, n in enumerate(y_val) if n in known]
    exemplars.temperature = fit_temperature(exemplars, x_val[rows], [y_val[i] for i in rows])
    exemplar_logits = exemplars.logits(torch.from_numpy(x_val).double(), exemplars.exemplars(names, embed)).numpy()
    report["encoder_exemplars"] = figures(exemplar_logits, labels, seen)
    combined = {w: figures(exemplar_logits + w * look_logits, labels, seen) for w in LOOK_WEIGHTS}
    report["exemplars_plus_looks"] = {f"{w:g}": row for w, row in combined.items()}
    best = max(LOOK_WEIGHTS, key=lambda w: (round(combined[w]["harmonic"], 12), -w))

    records, weights = novel_goal_decisions(val, train_vocab, summary["seed"])
    readouts = stop_readouts(model, records)  # the encoder's own naming (cosine, its saved bias)
    model.name_exemplars, model.seen_name_bias = exemplars, report["encoder_exemplars"]["bias"]
    exemplar_only = stop_readouts(model, records)["naming"]
    looks.weight = best
    model.name_looks, model.seen_name_bias = looks, combined[best]["bias"]
    with_looks = stop_readouts(model, records)["naming"]
    stop = {}
    for label, naming in (("encoder", readouts["naming"]), ("exemplars", exemplar_only),
                          (f"exemplars + {best:g} x observed looks", with_looks)):  # fmt: skip
        row = {}
        for weight in NAMING_WEIGHTS:
            top, hit = best_objects({**readouts, "naming": naming}, weight)
            chosen = choose_stop_thresholds(readouts["decision_logits"], top, hit, readouts["goal_in_view"],
                                            weights, beta=1.0)  # fmt: skip
            row[f"f1_at_naming_weight_{weight:g}"] = chosen["fbeta"]
            row[f"goal_top1_at_naming_weight_{weight:g}"] = float(hit[readouts["goal_in_view"]].mean())
        stop[label] = row
    report["stop_rule"] = stop
    text = json.dumps(report, indent=2)
    print(text)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")


if __name__ == "__main__":
    main()
