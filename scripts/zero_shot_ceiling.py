"""The best zero-shot naming any encoder could reach on this benchmark, with perfect perception.

The open-vocabulary targets (generalised top-1 of novel objects) are bounded by the benchmark
itself: a novel name's objects can only be named from what their look shares with the name's
meaning. This script measures that bound. It gives the encoder's job to an ideal observer that
sees each instance's exact shape family, colour and size (no rendering, no segmentation, no
viewpoint) and knows how looks follow names only from the training names:

* for a trained name, its look is known (its family, and its base colour and size as the mean of
  the per-instance jitter);
* for a name never trained on, the look is predicted from its MiniLM embedding by maps fitted on
  the trained names: a multinomial logistic regression for the family, ridges for colour (cos hue,
  sin hue, saturation, value) and log size, their residual spread measured by 5-fold
  cross-validation inside the trained names.

Each candidate name scores an instance by the log-likelihood of its look (family probability
times Gaussian colour and size). Classic top-1 ranks a novel object among the novel names alone;
generalised top-1 among trained and novel names together, with calibrated stacking (a bias taken
off every trained name's score). The bias is chosen on held-out *train* names (a seeded 15 % of the
training-only names, by `train.encoder.held_out_names`), then applied unchanged to the
evaluation-only names; the best bias per split is printed too, as the bound it is.

Run: python scripts/zero_shot_ceiling.py [--instances 20] [--json OUT]
"""

from __future__ import annotations

import argparse
import colorsys
import json
import math
from pathlib import Path

import numpy as np
from sklearn.linear_model import LogisticRegression

from scripts.appearance_study import choose_alpha, predict, ridge
from scripts.build_appearance import embed
from softnav.encoders.config import EncoderTrainConfig
from softnav.sim import appearance
from softnav.sim.vocabulary import goal_categories, train_only_categories
from softnav.train.encoder import choose_seen_bias, held_out_names, top1_hits

BIASES = np.arange(0.0, 40.01, 0.5)
FAMILY_FLOOR = 1e-3  # a trained name's family is known, up to this much doubt


def held_out_train_names(seed: int = 0) -> list[str]:
    """The training names an encoder of `seed` holds out, by its own rule, drawn from every training
    name (the encoder draws from the names its decisions hold, a subset)."""
    names = goal_categories("val_seen") + train_only_categories()
    return held_out_names(names, EncoderTrainConfig().held_out_names, seed)


def look_vector(family: str, color: tuple[int, int, int], size: tuple[float, float, float]) -> np.ndarray:
    """(7,) continuous look: cos hue, sin hue, saturation, value, log size (3); the family apart."""
    h, s, v = colorsys.rgb_to_hsv(*(c / 255.0 for c in color))
    return np.array([math.cos(2 * math.pi * h), math.sin(2 * math.pi * h), s, v, *np.log(size)])


def instances(names: list[str], per_name: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-instance looks (`appearance.instance_look`, the simulator's own jitter): (n, 7) looks,
    (n,) family indices, (n,) name indices."""
    rng = np.random.default_rng(seed)
    fams = appearance.families()
    looks, families, labels = [], [], []
    for i, name in enumerate(names):
        for _ in range(per_name):
            look = appearance.instance_look(name, rng)
            looks.append(look_vector(look.family, look.color, look.size))
            families.append(fams.index(look.family))
            labels.append(i)
    return np.asarray(looks), np.asarray(families), np.asarray(labels)


class IdealObserver:
    """Look log-likelihoods of candidate names, knowing trained names' looks and predicting the rest."""

    def __init__(self, trained: list[str], vectors: dict[str, np.ndarray], per_name: int, seed: int) -> None:
        fams = appearance.families()
        x = np.stack([vectors[n] for n in trained])
        base = np.stack([look_vector(*_base(n)) for n in trained])
        fam = np.array([fams.index(appearance.category_look(n).family) for n in trained])
        looks, _, labels = instances(trained, per_name, seed)
        self.jitter_var = ((looks - base[labels]) ** 2).mean(0) + 1e-6
        self.alpha = {part: choose_alpha(x, base[:, cols]) for part, cols in _PARTS.items()}
        self.weights = {part: ridge(x, base[:, cols], self.alpha[part]) for part, cols in _PARTS.items()}
        folds = np.random.default_rng(seed).permutation(len(x)) % 5
        residual = np.zeros_like(base)
        for k in range(5):
            for part, cols in _PARTS.items():
                w = ridge(x[folds != k], base[folds != k][:, cols], self.alpha[part])
                residual[folds == k, cols] = predict(w, x[folds == k]) - base[folds == k][:, cols]
        self.predict_var = (residual**2).mean(0) + self.jitter_var
        self.family_model = LogisticRegression(C=10.0, max_iter=2000).fit(x, fam)
        self.n_families = len(fams)
        self.trained = {n: (base[i], fam[i]) for i, n in enumerate(trained)}
        self.vectors = vectors

    def candidate(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(7,) mean look, (7,) variance, (F,) log family probabilities of a candidate name."""
        if name in self.trained:
            mean, fam = self.trained[name]
            logp = np.full(self.n_families, math.log(FAMILY_FLOOR))
            logp[fam] = math.log(1 - FAMILY_FLOOR)
            return mean, self.jitter_var, logp
        x = self.vectors[name][None]
        mean = np.concatenate([predict(self.weights[p], x)[0] for p in _PARTS])
        probs = np.full(self.n_families, 1e-6)
        probs[self.family_model.classes_] += self.family_model.predict_proba(x)[0]
        return mean, self.predict_var, np.log(probs / probs.sum())

    def scores(self, looks: np.ndarray, families: np.ndarray, names: list[str]) -> np.ndarray:
        """(n, len(names)) log-likelihood of each instance's look under each candidate name."""
        out = np.zeros((len(looks), len(names)))
        for j, name in enumerate(names):
            mean, var, logp = self.candidate(name)
            gauss = -0.5 * (((looks - mean) ** 2) / var + np.log(2 * math.pi * var)).sum(1)
            out[:, j] = gauss + logp[families]
        return out


_PARTS = {"colour": slice(0, 4), "size": slice(4, 7)}


def _base(name: str) -> tuple[str, tuple[int, int, int], tuple[float, float, float]]:
    look = appearance.category_look(name)
    return look.family, look.color, look.size


def generalised(scores: np.ndarray, labels: np.ndarray, seen: np.ndarray, bias: float) -> float:
    """Top-1 of novel-name instances among all candidates, `bias` taken off the trained ones."""
    return float(top1_hits(scores, labels, seen, bias).mean())


def evaluate(observer: IdealObserver, trained: list[str], novel: list[str], per_name: int, seed: int,
             bias: float | None) -> dict[str, float]:  # fmt: skip
    looks, families, labels = instances(novel, per_name, seed + 1)
    classic = observer.scores(looks, families, novel)
    candidates = trained + novel
    full = observer.scores(looks, families, candidates)
    seen = np.array([1.0] * len(trained) + [0.0] * len(novel))
    shifted = labels + len(trained)
    curve = [generalised(full, shifted, seen, b) for b in BIASES]
    out = {
        "novel_names": float(len(novel)),
        "candidates": float(len(candidates)),
        "classic_top1": float((classic.argmax(1) == labels).mean()),
        "classic_chance": 1.0 / len(novel),
        "generalised_top1_uncalibrated": curve[0],
        "best_bias": float(BIASES[int(np.argmax(curve))]),
        "generalised_top1_best_bias": float(max(curve)),
    }
    if bias is not None:
        out["generalised_top1_held_out_bias"] = generalised(full, shifted, seen, bias)
    return out


def choose_bias(observer: IdealObserver, trained: list[str], novel: list[str], per_name: int, seed: int) -> float:
    """The bias maximising the harmonic mean of seen and novel top-1 (`choose_seen_bias`, on this
    observer's log-likelihood scale)."""
    candidates = trained + novel
    seen = np.array([1.0] * len(trained) + [0.0] * len(novel))
    nl, nf, nlab = instances(novel, per_name, seed + 2)
    sl, sf, slab = instances(trained, max(1, per_name // 4), seed + 3)
    novel_scores, seen_scores = observer.scores(nl, nf, candidates), observer.scores(sl, sf, candidates)

    logits, labels = np.vstack([novel_scores, seen_scores]), np.concatenate([nlab + len(trained), slab])
    return choose_seen_bias(logits, labels, seen, candidates=tuple(float(b) for b in BIASES))["seen_name_bias"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--instances", type=int, default=20, help="instances drawn per name")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    seen, extra = goal_categories("val_seen"), train_only_categories()
    novel_splits = {s: goal_categories(s) for s in ("val_seen_synonyms", "val_unseen")}
    names = sorted(set(seen + extra).union(*novel_splits.values()))
    vectors = dict(zip(names, embed(names), strict=True))
    held = held_out_train_names(args.seed)
    fit = [n for n in seen + extra if n not in held]
    observer = IdealObserver(fit, vectors, args.instances, args.seed)
    bias = choose_bias(observer, fit, held, args.instances, args.seed)
    report = {
        "held_out_train_names": evaluate(observer, fit, held, args.instances, args.seed, bias),
        "chosen_bias": bias,
    }
    full = IdealObserver(seen + extra, vectors, args.instances, args.seed)
    for split, novel in novel_splits.items():
        report[split] = evaluate(full, seen + extra, novel, args.instances, args.seed, bias)
    text = json.dumps(report, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")


if __name__ == "__main__":
    main()
