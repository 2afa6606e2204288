"""Does the open-vocabulary head's comparison with raw name embeddings limit zero-shot naming?

A cheap check, before retraining the scene encoder: the encoder's job is reduced to its naming head
over ideal looks (each instance's exact family one-hot, colour and log size, as in
`scripts/zero_shot_ceiling.py`). An object MLP maps a look into MiniLM space and is trained, as the
encoder's head is, with cross-entropy of scaled cosines against the trained names. The names go in
either as their raw MiniLM embeddings (the encoder today) or through a learned name tower
(`scene_encoder.name_tower`: linear or a residual MLP). Scored on held-out *train* names: classic and
generalised top-1, the latter with calibrated stacking at the bias that maximises the harmonic mean
of seen and novel top-1 (`choose_seen_bias`).

Run: python scripts/name_tower_check.py [--epochs 60] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from scripts.build_appearance import embed
from scripts.zero_shot_ceiling import held_out_train_names, instances
from softnav.sim import appearance
from softnav.sim.vocabulary import goal_categories, train_only_categories
from softnav.train.encoder import choose_seen_bias

TOWERS = ("none", "linear", "mlp", "low-rank-16")


class NameTower(nn.Module):
    """A name embedding -> the space objects are named in: "none" is the raw embedding, "linear" a
    learned map initialised to the identity, "mlp" the embedding plus a residual MLP whose last layer
    starts at zero (both start where "none" is), "low-rank-K" a learned map to K dimensions."""

    def __init__(self, kind: str, dim: int) -> None:
        super().__init__()
        self.kind = kind
        if kind == "linear":
            self.map = nn.Linear(dim, dim)
            with torch.no_grad():
                self.map.weight.copy_(torch.eye(dim))
                self.map.bias.zero_()
        elif kind == "mlp":
            self.map = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, dim))
            with torch.no_grad():
                self.map[2].weight.zero_()
                self.map[2].bias.zero_()
        elif kind.startswith("low-rank-"):
            self.map = nn.Linear(dim, int(kind.rsplit("-", 1)[1]))

    @property
    def out_dim(self) -> int | None:
        return self.map.out_features if self.kind.startswith("low-rank-") else None

    def forward(self, embeddings: torch.Tensor) -> torch.Tensor:
        if self.kind == "none":
            return embeddings
        if self.kind == "mlp":
            return embeddings + self.map(embeddings)
        return self.map(embeddings)


def features(names: list[str], per_name: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    looks, families, labels = instances(names, per_name, seed)
    onehot = np.eye(len(appearance.families()))[families]
    return torch.tensor(np.hstack([looks, onehot]), dtype=torch.float32), torch.tensor(labels)


def train(tower: str, fit: list[str], vectors: torch.Tensor, args: argparse.Namespace) -> tuple[nn.Module, nn.Module]:
    torch.manual_seed(args.seed)
    x, y = features(fit, args.instances, args.seed)
    names = NameTower(tower, vectors.shape[1])
    objects = nn.Sequential(nn.Linear(x.shape[1], 256), nn.GELU(), nn.Linear(256, 256), nn.GELU(),
                            nn.Linear(256, names.out_dim or vectors.shape[1]))  # fmt: skip
    scale = nn.Parameter(torch.tensor(float(np.log(1 / 0.07))))
    params = [*objects.parameters(), *names.parameters(), scale]
    opt = torch.optim.AdamW(params, lr=1e-3, weight_decay=0.01)
    for _ in range(args.epochs):
        for idx in torch.randperm(len(x)).split(64):
            codes = F.normalize(names(vectors), dim=-1)
            logits = scale.exp().clamp(max=100) * F.normalize(objects(x[idx]), dim=-1) @ codes.T
            loss = F.cross_entropy(logits, y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
    return objects.eval(), names.eval()


def score(tower: str, fit: list[str], held: list[str], vectors: dict[str, torch.Tensor],
          args: argparse.Namespace) -> dict[str, float]:  # fmt: skip
    candidates = fit + held
    table = torch.stack([vectors[n] for n in candidates])
    objects, names = train(tower, fit, table[: len(fit)], args)
    with torch.no_grad():
        name_codes = F.normalize(names(table), dim=-1)
    seen = np.array([1.0] * len(fit) + [0.0] * len(held))

    @torch.no_grad()
    def logits(x: torch.Tensor) -> np.ndarray:
        return (F.normalize(objects(x), dim=-1) @ name_codes.T).numpy() * 100

    nx, ny = features(held, args.instances, args.seed + 1)
    sx, sy = features(fit, max(1, args.instances // 4), args.seed + 2)
    novel, seen_logits = logits(nx), logits(sx)
    novel_labels = ny.numpy() + len(fit)

    choice = choose_seen_bias(np.vstack([novel, seen_logits]), np.concatenate([novel_labels, sy.numpy()]), seen)
    return {
        "classic_top1": float((novel[:, len(fit) :].argmax(1) == ny.numpy()).mean()),
        "generalised_top1_uncalibrated": choice["novel_top1_at_0"],
        "generalised_top1_calibrated": choice["novel_top1"],
        "seen_top1_calibrated": choice["seen_top1"],
        "bias": choice["seen_name_bias"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--instances", type=int, default=20)
    parser.add_argument("--epochs", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(1)
    seen, extra = goal_categories("val_seen"), train_only_categories()
    held = held_out_train_names()
    fit = [n for n in seen + extra if n not in held]
    vectors = {n: torch.tensor(v, dtype=torch.float32) for n, v in zip(fit + held, embed(fit + held), strict=True)}
    report = {"fit_names": len(fit), "held_out_names": len(held), "epochs": args.epochs}
    for tower in TOWERS:
        report[tower] = score(tower, fit, held, vectors, args)
        print(tower, json.dumps(report[tower]), flush=True)
    if args.json:
        args.json.write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
