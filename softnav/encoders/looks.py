"""Naming objects by their observed looks: colour and size measured from the agent's own objects.

The encoder names an object from its learned open-vocabulary embedding. For a name it never
trained on that is weak (docs/results-open-vocabulary.md): its map from a look back to a name
runs the hard way, and its embedding keeps only part of what the points show. This module adds a
second, direct witness, the zero-shot literature's attribute route (Lampert et al., "Attribute-
based classification for zero-shot visual object categorization", TPAMI 2014), with attributes
that need no annotation because the object bank measures them:

* an object's look is the median colour of its fused points (cos hue, sin hue, saturation,
  value) and the log of its box's height and larger and smaller floor-plane extent;
* a trained name's look is the mean over its objects on the training homes; a ridge from a name's
  MiniLM embedding to its look, fitted over the trained names, predicts the look of any other
  name (strength by 5-fold cross-validation inside the trained names);
* an object's score for a name is the Gaussian log-likelihood of its look: per-attribute variance
  pooled within names, plus, for a predicted look, the ridge's cross-validated residual variance.

`SceneEncoder.name_logits` adds `weight` times that score to its own name logits; the weight is
chosen on held-out train homes and names (`train.encoder.choose_name_looks`), never on a
validation split. Nothing here is learned by gradient, so it is fitted to a trained encoder
after the fact (`scripts/fit_name_exemplars.py --looks`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

LOOKS_NAME = "name_looks.json"
LOOK_ATTRIBUTES = ("cos hue", "sin hue", "saturation", "value", "log height", "log larger extent",
                   "log smaller extent")  # fmt: skip
LOOK_DIM = len(LOOK_ATTRIBUTES)
RIDGE_STRENGTHS = (0.01, 0.1, 1.0, 10.0, 100.0)  # candidates of the cross-validated ridge
MIN_NAMES = 3  # trained names needed to fit the ridge and cross-validate it
_MIN_EXTENT = 1e-3  # metres: a box side below this (a flat or unseen side) counts as this


def object_looks(points: torch.Tensor, point_mask: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
    """(..., No, 7) fp32 look of each object from `SceneBatch` fields: points (..., No, P, 6) with RGB
    in [0, 1] after xyz, their mask (..., No, P) and the box (..., No, 7; size in 3:6, height at 4).
    An object without points gets the colour black."""
    rgb = points[..., 3:6].float().masked_fill(~point_mask[..., None], float("nan"))
    rgb = torch.nan_to_num(rgb.nanmedian(dim=-2).values, nan=0.0)  # (..., No, 3)
    value, _ = rgb.max(dim=-1)
    chroma = value - rgb.min(dim=-1).values
    saturation = torch.where(value > 0, chroma / value.clamp_min(1e-12), torch.zeros_like(value))
    r, g, b = rgb.unbind(-1)
    safe = chroma.clamp_min(1e-12)
    hue = torch.where(value == r, ((g - b) / safe) % 6.0, torch.where(value == g, (b - r) / safe + 2.0,
                                                                     (r - g) / safe + 4.0))  # fmt: skip
    hue = torch.where(chroma > 0, hue / 6.0, torch.zeros_like(hue))  # colorsys: grey has hue 0
    size = box[..., 3:6].float().clamp_min(_MIN_EXTENT).log()
    height = size[..., 1]
    larger, smaller = torch.maximum(size[..., 0], size[..., 2]), torch.minimum(size[..., 0], size[..., 2])
    angle = 2.0 * math.pi * hue
    return torch.stack([angle.cos(), angle.sin(), saturation, value, height, larger, smaller], dim=-1)


@dataclass
class NameLooks:
    """Trained names' measured looks and the ridge that predicts the others' (see module doc)."""

    names: list[str]  # the trained names, in the order of `means`
    means: np.ndarray  # (V, 7) their looks
    within_var: np.ndarray  # (7,) pooled variance of an object's look around its name's
    ridge: np.ndarray  # (E + 1, 7) [name embedding, 1] -> predicted look
    residual_var: np.ndarray  # (7,) cross-validated variance of the ridge's prediction
    ridge_strength: float
    weight: float = 1.0  # the multiple of the log-likelihood added to the encoder's name logits

    def looks(self, names: list[str], embeddings: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """(N, 7) look and (N, 7) variance of each name: measured when trained, else predicted from
        its embedding (row i of `embeddings`; an image goal, which has no name, passes "")."""
        emb = embeddings.detach().float().cpu().numpy().astype(np.float64)
        if emb.shape != (len(names), self.ridge.shape[0] - 1):
            width = self.ridge.shape[0] - 1
            raise ValueError(f"name embeddings {emb.shape} for {len(names)} names; expected ({len(names)}, {width})")
        mean = np.hstack([emb, np.ones((len(names), 1))]) @ self.ridge
        var = np.tile(self.within_var + self.residual_var, (len(names), 1))
        index = {n: i for i, n in enumerate(self.names)}
        for i, name in enumerate(names):
            if name in index:
                mean[i], var[i] = self.means[index[name]], self.within_var
        return mean, var

    def log_likelihoods(self, looks: torch.Tensor, names: list[str], embeddings: torch.Tensor) -> torch.Tensor:
        """(..., N) fp64 Gaussian log-likelihood of each object's look (..., 7) under each name."""
        if looks.shape[-1] != LOOK_DIM:
            raise ValueError(f"object looks must end in {LOOK_DIM} attributes, got shape {tuple(looks.shape)}")
        mean, var = (torch.from_numpy(a).to(looks.device) for a in self.looks(names, embeddings))
        diff = looks.double()[..., None, :] - mean  # (..., N, 7)
        return -0.5 * ((diff**2) / var + torch.log(2.0 * math.pi * var)).sum(-1)

    def save(self, directory: str | Path) -> None:
        data = {"names": self.names, "means": self.means.tolist(), "within_var": self.within_var.tolist(),
                "ridge": self.ridge.tolist(), "residual_var": self.residual_var.tolist(),
                "ridge_strength": self.ridge_strength, "weight": self.weight}  # fmt: skip
        (Path(directory) / LOOKS_NAME).write_text(json.dumps(data))

    @classmethod
    def load(cls, directory: str | Path) -> NameLooks | None:
        """The looks saved in `directory`; None when it has none (an encoder naming without them)."""
        path = Path(directory) / LOOKS_NAME
        if not path.is_file():
            return None
        data = json.loads(path.read_text())
        try:
            names = data["names"]
            means, ridge = np.asarray(data["means"], np.float64), np.asarray(data["ridge"], np.float64)
            within, residual = np.asarray(data["within_var"], np.float64), np.asarray(data["residual_var"], np.float64)
            weight, strength = float(data["weight"]), float(data["ridge_strength"])
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{path}: not a name-looks file ({err})") from None
        shapes_ok = (means.shape == (len(names), LOOK_DIM) and ridge.ndim == 2 and ridge.shape[1] == LOOK_DIM
                     and within.shape == residual.shape == (LOOK_DIM,))  # fmt: skip
        if not shapes_ok or not (within > 0).all() or not (residual >= 0).all() or not math.isfinite(weight):
            raise ValueError(f"{path}: expected a {LOOK_DIM}-attribute look per name, positive variances, a weight")
        return cls(list(names), means, within, ridge, residual, strength, weight)


def _ridge(x: np.ndarray, y: np.ndarray, strength: float) -> np.ndarray:
    x1 = np.hstack([x, np.ones((len(x), 1))])
    reg = strength * np.eye(x1.shape[1])
    reg[-1, -1] = 0.0  # the intercept is not shrunk
    return np.linalg.solve(x1.T @ x1 + reg, x1.T @ y)


def _predict(w: np.ndarray, x: np.ndarray) -> np.ndarray:
    return np.hstack([x, np.ones((len(x), 1))]) @ w


def fit_name_looks(
    looks: np.ndarray, labels: list[str], name_embeddings: dict[str, np.ndarray], seed: int = 0
) -> NameLooks:
    """Looks from the training homes' labelled objects (`looks` (n, 7), their names), the ridge's
    strength and residual by seeded cross-validation over the names (5 folds, fewer for fewer
    names); weight 1."""
    x_obj = np.asarray(looks, dtype=np.float64)
    if x_obj.ndim != 2 or x_obj.shape[1] != LOOK_DIM or len(x_obj) != len(labels):
        raise ValueError(f"looks must be (n, {LOOK_DIM}) with one name each, got {x_obj.shape} for {len(labels)}")
    names = sorted(set(labels))
    if len(names) < MIN_NAMES:
        raise ValueError(f"name looks need objects of at least {MIN_NAMES} names (cross-validation), got {names}")
    y = np.searchsorted(names, np.asarray(labels))
    means = np.stack([x_obj[y == i].mean(0) for i in range(len(names))])
    within = ((x_obj - means[y]) ** 2).mean(0) + 1e-4
    emb = np.stack([np.asarray(name_embeddings[n], np.float64) for n in names])
    n_folds = min(5, len(names))
    folds = np.random.default_rng([seed, 17]).permutation(len(names)) % n_folds

    def residuals(strength: float) -> np.ndarray:
        out = np.zeros_like(means)
        for k in range(n_folds):
            w = _ridge(emb[folds != k], means[folds != k], strength)
            out[folds == k] = _predict(w, emb[folds == k]) - means[folds == k]
        return out

    errors = {s: float((residuals(s) ** 2).sum()) for s in RIDGE_STRENGTHS}
    strength = min(RIDGE_STRENGTHS, key=lambda s: (errors[s], s))
    residual = (residuals(strength) ** 2).mean(0)
    return NameLooks(names, means, within, _ridge(emb, means, strength), residual, strength)
