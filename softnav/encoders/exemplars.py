"""Naming objects by predicted name exemplars: how the encoder names what it never trained on.

The open-vocabulary head maps each object into MiniLM space and is trained on the cosine with its
name's embedding. Ranking names by that cosine asks the map to run backwards, from a look to every
direction of a name's meaning, most of which no look carries; for a name never trained on it
ranks poorly (docs/results-open-vocabulary.md). This module runs the map forwards instead, as the
zero-shot literature that predicts unseen classes' visual exemplars does (Changpinyo et al.,
ICCV 2017; mapping from the semantic side also avoids the hubness of the other direction, Shigeto
et al., 2015):

* the object embeddings are whitened by their within-name covariance (shrunk toward its mean
  eigenvalue), so that a difference counts by how rarely instances of one name differ that way;
* each trained name's exemplar is the mean whitened embedding of its objects on the training
  homes;
* a ridge from a name's MiniLM embedding to its exemplar, fitted over the trained names, predicts
  the exemplar of any other name;
* an object's logit for a name is its Gaussian log-likelihood under the name's exemplar (a shared
  unit covariance in the whitened space), over a temperature fitted to the trained names' objects
  on held-out train homes.

Shrinkage and ridge strength are chosen on held-out train homes and names (`choose_name_exemplars`
in `train/encoder.py`), never on a validation split.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import load_file, save_file

EXEMPLARS_NAME = "name_exemplars.safetensors"
EXEMPLARS_META = "name_exemplars.json"
TEMPERATURES = tuple(float(t) for t in np.geomspace(0.5, 200.0, 41))


@dataclass
class NameExemplars:
    """Whitening, trained names' exemplars and the ridge that predicts the others' (see module doc)."""

    names: list[str]  # the trained names, in the order of `means`
    means: np.ndarray  # (V, D) their exemplars, in the whitened space
    whiten: np.ndarray  # (D, D) object embedding -> whitened space (applied as x @ whiten)
    ridge: np.ndarray  # (E + 1, D) [name embedding, 1] -> predicted exemplar
    temperature: float
    shrinkage: float
    ridge_strength: float

    def exemplars(self, names: list[str], embeddings: torch.Tensor) -> np.ndarray:
        """(N, D) exemplar of each name: its objects' mean when trained, else the ridge's prediction
        from its embedding (row i of `embeddings`; an image goal, which has no name, passes "")."""
        emb = embeddings.detach().float().cpu().numpy().astype(np.float64)
        if emb.shape != (len(names), self.ridge.shape[0] - 1):
            width = self.ridge.shape[0] - 1
            raise ValueError(f"name embeddings {emb.shape} for {len(names)} names; expected ({len(names)}, {width})")
        out = np.hstack([emb, np.ones((len(names), 1))]) @ self.ridge
        index = {n: i for i, n in enumerate(self.names)}
        for i, name in enumerate(names):
            if name in index:
                out[i] = self.means[index[name]]
        return out

    def scores(self, object_text: torch.Tensor, exemplars: np.ndarray) -> torch.Tensor:
        """(..., N) fp64 log-likelihood of each object under each exemplar, before the temperature
        (the object's own squared norm is the same for every name, so it is left out)."""
        white = object_text.detach().double() @ torch.from_numpy(self.whiten).to(object_text.device)
        ex = torch.from_numpy(exemplars).to(object_text.device)
        return white @ ex.T - 0.5 * (ex**2).sum(-1)

    def logits(self, object_text: torch.Tensor, exemplars: np.ndarray) -> torch.Tensor:
        """(..., N) `scores` over the temperature, in the objects' dtype."""
        return (self.scores(object_text, exemplars) / self.temperature).to(object_text.dtype)

    def save(self, directory: str | Path) -> None:
        out = Path(directory)
        save_file({"means": self.means, "whiten": self.whiten, "ridge": self.ridge}, str(out / EXEMPLARS_NAME))
        meta = {"names": self.names, "temperature": self.temperature, "shrinkage": self.shrinkage,
                "ridge_strength": self.ridge_strength}  # fmt: skip
        (out / EXEMPLARS_META).write_text(json.dumps(meta, indent=1))

    @classmethod
    def load(cls, directory: str | Path) -> NameExemplars | None:
        """The exemplars saved in `directory`; None when it has none (an encoder ranking by cosine)."""
        path = Path(directory)
        if not (path / EXEMPLARS_NAME).is_file():
            return None
        if not (path / EXEMPLARS_META).is_file():
            raise FileNotFoundError(f"{path / EXEMPLARS_NAME} has no {EXEMPLARS_META} beside it")
        arrays, meta = load_file(str(path / EXEMPLARS_NAME)), json.loads((path / EXEMPLARS_META).read_text())
        names = meta.get("names")
        if not isinstance(names, list) or len(names) != len(arrays["means"]):
            count = len(arrays["means"])
            raise ValueError(f"{path / EXEMPLARS_META}: 'names' must list one name per exemplar ({count})")
        temperature = meta.get("temperature")
        if not isinstance(temperature, (int, float)) or not math.isfinite(temperature) or temperature <= 0:
            raise ValueError(f"{path / EXEMPLARS_META}: temperature {temperature!r} is not a positive number")
        return cls(names, arrays["means"], arrays["whiten"], arrays["ridge"], float(temperature),
                   float(meta.get("shrinkage", 0.0)), float(meta.get("ridge_strength", 0.0)))  # fmt: skip


def fit_name_exemplars(
    embeddings: np.ndarray, labels: list[str], name_embeddings: dict[str, np.ndarray], shrinkage: float,
    ridge_strength: float,
) -> NameExemplars:  # fmt: skip
    """Exemplars from the training homes' labelled objects (`embeddings` (n, D), their names), with
    temperature 1 (`fit_temperature` sets it on held-out homes)."""
    if not 0.0 < shrinkage <= 1.0 or ridge_strength < 0:
        raise ValueError(f"shrinkage {shrinkage} must be in (0, 1] and ridge strength {ridge_strength} at least 0")
    x = np.asarray(embeddings, dtype=np.float64)
    y = np.asarray(labels)
    names = sorted(set(labels))
    if len(names) < 2:
        raise ValueError(f"name exemplars need objects of at least two names, got {names}")
    means = np.stack([x[y == n].mean(0) for n in names])
    resid = x - means[np.searchsorted(names, y)]
    within = resid.T @ resid / len(x)
    shrunk = (1 - shrinkage) * within + shrinkage * np.trace(within) / len(within) * np.eye(len(within))
    values, vectors = np.linalg.eigh(shrunk)
    whiten = vectors @ np.diag(values.clip(1e-12) ** -0.5) @ vectors.T
    white_means = means @ whiten
    e = np.hstack([np.stack([name_embeddings[n] for n in names]).astype(np.float64), np.ones((len(names), 1))])
    reg = ridge_strength * np.eye(e.shape[1])
    reg[-1, -1] = 0.0  # the intercept is not shrunk
    ridge = np.linalg.solve(e.T @ e + reg, e.T @ white_means)
    return NameExemplars(names, white_means, whiten, ridge, 1.0, shrinkage, ridge_strength)


def fit_temperature(exemplars: NameExemplars, embeddings: np.ndarray, labels: list[str]) -> float:
    """The temperature that maximises the likelihood of trained-name objects' own names among the
    trained names (on held-out homes): the softmax over names is then a calibrated probability."""
    index = {n: i for i, n in enumerate(exemplars.names)}
    keep = [i for i, n in enumerate(labels) if n in index]
    if not keep:
        raise ValueError("fit_temperature needs objects of trained names")
    target = np.array([index[labels[i]] for i in keep])
    raw = exemplars.scores(torch.from_numpy(np.asarray(embeddings)[keep]), exemplars.means).numpy()

    def nll(t: float) -> float:
        z = raw / t
        z = z - z.max(1, keepdims=True)
        return float(-(z[np.arange(len(z)), target] - np.log(np.exp(z).sum(1))).mean())

    return min(TEMPERATURES, key=nll)
