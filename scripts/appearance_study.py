"""How much of a name's meaning its look carries, and whether evaluation-only names look unlike seen ones.

Two questions from the open-vocabulary study (docs/results-open-vocabulary.md):

1. Can a name's look be predicted from its MiniLM embedding by a map fitted on the training names
   alone? A ridge from the embedding to the look (shape family, hue as a unit vector, saturation,
   value, log size), fitted on the names that furnish train homes, is scored on the evaluation-only
   names: family accuracy and R² of the colour and size parts. It is fitted twice: on the 42
   val_seen names (the old training vocabulary) and on all training names (val_seen plus the
   training-only names), which is what more names buy an encoder that must learn the same map.
2. Are an evaluation-only name's objects distinguishable from those of its nearest val_seen name
   (by MiniLM cosine)? Two names are counted indistinguishable when they share a family and their
   instance ranges overlap in hue, saturation, value and every size axis (`appearance.py`'s jitter).

The ridge strength is chosen by 5-fold cross-validation within the fitting names only.
Run: python scripts/appearance_study.py [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from scripts.build_appearance import embed
from softnav.sim import appearance
from softnav.sim.vocabulary import evaluation_only_categories, goal_categories, train_only_categories

ALPHAS = (0.01, 0.1, 1.0, 10.0, 100.0)


def look_features(names: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """(n, 6) continuous look (cos hue, sin hue, saturation, value, log width/height/depth... as 3)
    and (n,) family indices."""
    data = json.loads((Path(appearance.__file__).parents[1] / "data" / "appearance.json").read_text())
    fams = list(data["families"])
    rows, families = [], []
    for n in names:
        entry = data["categories"][n]
        h, s, v = entry["hsv"]
        size = np.log(np.asarray(entry["size"], dtype=np.float64))
        rows.append([math.cos(2 * math.pi * h), math.sin(2 * math.pi * h), s, v, *size])
        families.append(fams.index(entry["family"]))
    return np.asarray(rows), np.asarray(families)


def ridge(x: np.ndarray, y: np.ndarray, alpha: float) -> np.ndarray:
    x1 = np.hstack([x, np.ones((len(x), 1))])
    reg = alpha * np.eye(x1.shape[1])
    reg[-1, -1] = 0.0
    return np.linalg.solve(x1.T @ x1 + reg, x1.T @ y)


def predict(w: np.ndarray, x: np.ndarray) -> np.ndarray:
    return np.hstack([x, np.ones((len(x), 1))]) @ w


def choose_alpha(x: np.ndarray, y: np.ndarray, seed: int = 0) -> float:
    folds = np.random.default_rng(seed).permutation(len(x)) % 5
    errors = []
    for alpha in ALPHAS:
        err = 0.0
        for k in range(5):
            w = ridge(x[folds != k], y[folds != k], alpha)
            err += float(((predict(w, x[folds == k]) - y[folds == k]) ** 2).sum())
        errors.append(err)
    return ALPHAS[int(np.argmin(errors))]


def r2(pred: np.ndarray, true: np.ndarray) -> float:
    return 1.0 - float(((pred - true) ** 2).sum()) / float(((true - true.mean(0)) ** 2).sum())


def predictability(fit: list[str], test: list[str], vectors: dict[str, np.ndarray]) -> dict[str, float]:
    """Ridge from embedding to look, fitted on `fit`, scored on `test`."""
    xf, xt = np.stack([vectors[n] for n in fit]), np.stack([vectors[n] for n in test])
    (lf, ff), (lt, ft) = look_features(fit), look_features(test)
    n_fam = len(json.loads((Path(appearance.__file__).parents[1] / "data" / "appearance.json").read_text())["families"])
    onehot = np.eye(n_fam)[ff]
    out = {"fit_names": float(len(fit)), "test_names": float(len(test))}
    alpha = choose_alpha(xf, onehot)
    out["family_accuracy"] = float((predict(ridge(xf, onehot, alpha), xt).argmax(1) == ft).mean())
    out["family_majority"] = float((ft == np.bincount(ff).argmax()).mean())
    for part, cols in (("colour", slice(0, 4)), ("size", slice(4, 7))):
        alpha = choose_alpha(xf, lf[:, cols])
        out[f"{part}_r2"] = r2(predict(ridge(xf, lf[:, cols], alpha), xt), lt[:, cols])
    return out


def indistinguishable(a: str, b: str) -> bool:
    la, lb = appearance.category_look(a), appearance.category_look(b)
    if la.family != lb.family:
        return False
    data = json.loads((Path(appearance.__file__).parents[1] / "data" / "appearance.json").read_text())
    ha, hb = data["categories"][a]["hsv"], data["categories"][b]["hsv"]
    dh = abs(ha[0] - hb[0]) % 1.0
    if (
        min(dh, 1 - dh) > 2 * appearance.HUE_JITTER
        or max(abs(ha[1] - hb[1]), abs(ha[2] - hb[2])) > 2 * appearance.SV_JITTER
    ):
        return False
    ratio = np.abs(np.log(np.divide(la.size, lb.size)))
    return bool((ratio <= math.log((1 + appearance.SIZE_JITTER) / (1 - appearance.SIZE_JITTER))).all())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    seen, extra, held = goal_categories("val_seen"), train_only_categories(), evaluation_only_categories()
    names = seen + extra + held
    vectors = dict(zip(names, embed(names), strict=True))
    report = {
        "predict_look_from_name": {
            "val_seen names only": predictability(seen, held, vectors),
            "all training names": predictability(seen + extra, held, vectors),
        },
    }
    for split in ("val_seen_synonyms", "val_unseen"):
        rows = []
        for n in goal_categories(split):
            nearest = max(seen, key=lambda s: float(vectors[n] @ vectors[s]))
            rows.append({
                "name": n, "nearest_seen": nearest, "cosine": round(float(vectors[n] @ vectors[nearest]), 3),
                "same_family": appearance.category_look(n).family == appearance.category_look(nearest).family,
                "indistinguishable": indistinguishable(n, nearest),
            })  # fmt: skip
        report[split] = {
            "names": len(rows),
            "same_family_as_nearest_seen": sum(r["same_family"] for r in rows),
            "indistinguishable_from_nearest_seen": sum(r["indistinguishable"] for r in rows),
            "indistinguishable": [f"{r['name']} ~ {r['nearest_seen']}" for r in rows if r["indistinguishable"]],
        }
    text = json.dumps(report, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")


if __name__ == "__main__":
    main()
