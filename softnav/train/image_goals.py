"""Fit the image-goal map on the GOAT train split (`softnav train image-goals`).

What it learns from: every image goal that the train split's scene files store, of every goal
instance in the train homes (not only those an episode asks for), rendered from its stored camera
at the agent's sensor size, as the agent receives it (`sim.image_goals.render_image_goal`). Its
target is the mean MiniLM token state of the instance's category name, what the same goal given as
a category conditions the encoder on (`encoders/image_goal.py`).

How: the visual backbone's pooled features are standardised, then a ridge map to the target is
solved in closed form. The penalty is chosen on held-out train homes (`image_goal.val_fraction`,
whole homes, `train.holdout.split_by_scene`) by the share of held-out goals whose prediction is
nearest (cosine of pooled embeddings) to their own category among the train split's names; the
map is then refitted on every train home. No validation split is read.

Resumable: each home's features are cached as it is done (`<out>/image_goal/cache/`), so a killed
fit starts again at the next home; the cache is removed once the map is written.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from softnav._configbase import to_dict
from softnav.encoders.config import ImageGoalConfig, VisualConfig
from softnav.encoders.image_goal import ImageGoalMap, image_goal_dir
from softnav.encoders.scene import CONFIG_NAME as ENCODER_CONFIG
from softnav.encoders.text import TextEncoder
from softnav.encoders.visual import VisualStream
from softnav.sim.config import SimConfig
from softnav.sim.episode_files import StoredImageGoal, read_split_image_goals
from softnav.sim.image_goals import render_image_goal
from softnav.sim.multigoal import task_root
from softnav.train.holdout import split_by_scene

SUMMARY_NAME = "fit_summary.json"
CACHE_SUBDIR = "cache"


class ImageGoalFitError(ValueError):
    """The fit cannot run on what it was given (no image goals, no encoder)."""


def home_features(goals: list[StoredImageGoal], model: ImageGoalMap, sim: SimConfig, data_dir: Path) -> np.ndarray:
    """(n, F) pooled backbone features of one home's image goals, rendered as the agent gets them."""
    from softnav.sim.benchmark import load_home
    from softnav.sim.env import build_scene

    scene = build_scene(load_home(data_dir, goals[0].scene_id), sim, render_threads=1)
    out = []
    batch = model.cfg.batch_size
    width, height = sim.width, sim.height
    for start in range(0, len(goals), batch):
        chunk = goals[start : start + batch]
        images = np.stack([render_image_goal(scene.renderer, g.goal, width, height) for g in chunk])
        out.append(model.features(images).numpy())
    return np.concatenate(out).astype(np.float32)


def collect(goals: list[StoredImageGoal], model: ImageGoalMap, sim: SimConfig, data_dir: Path, cache: Path,
            progress: bool = True) -> np.ndarray:  # fmt: skip
    """Every goal's features, home by home; a home already in `cache` is read back, not rendered."""
    cache.mkdir(parents=True, exist_ok=True)
    by_home: dict[str, list[int]] = {}
    for i, goal in enumerate(goals):
        by_home.setdefault(goal.scene_id, []).append(i)
    features: list[np.ndarray | None] = [None] * len(goals)
    for scene_id in tqdm(sorted(by_home), desc="image goals", unit="home", disable=not progress):
        index = by_home[scene_id]
        path = cache / f"{scene_id}.npy"
        if path.is_file():
            feats = np.load(path)
        else:
            feats = home_features([goals[i] for i in index], model, sim, data_dir)
            tmp = path.with_suffix(".tmp.npy")
            np.save(tmp, feats)
            tmp.replace(path)  # a home's cache is whole or absent
        if feats.shape[0] != len(index):
            raise ImageGoalFitError(f"{path}: {feats.shape[0]} cached goals, the home has {len(index)}; delete it")
        for row, feat in zip(index, feats, strict=True):
            features[row] = feat
    return np.stack(features)  # type: ignore[arg-type]


def name_states(text: TextEncoder, names: list[str]) -> np.ndarray:
    """(n, 384) mean MiniLM token state of each name: its pooled embedding before normalisation."""
    feats = text.encode_features(names)
    mask = feats.mask.unsqueeze(-1).float()
    return ((feats.states * mask).sum(1) / mask.sum(1)).numpy().astype(np.float64)


def fit_ridge(x: np.ndarray, y: np.ndarray, penalty: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(mean, scale, weight, bias) of a ridge map from standardised `x` to `y`; the penalty is per
    sample (scaled by n), so one value means the same on a held-out fit and on the full one."""
    mean = x.mean(0)
    scale = x.std(0)
    scale = np.where(scale > 1e-8, scale, 1.0)
    z = (x - mean) / scale
    y_mean = y.mean(0)
    gram = z.T @ z + penalty * len(z) * np.eye(z.shape[1])
    weight = np.linalg.solve(gram, z.T @ (y - y_mean))
    return mean, scale, weight, y_mean


def retrieval(predicted: np.ndarray, categories: np.ndarray, names: list[str], states: np.ndarray) -> dict[str, float]:
    """Top-1 and top-5: how often a goal's own category is among the names nearest its prediction."""
    pred = predicted / np.linalg.norm(predicted, axis=1, keepdims=True).clip(1e-12)
    ref = states / np.linalg.norm(states, axis=1, keepdims=True).clip(1e-12)
    order = np.argsort(-(pred @ ref.T), axis=1)
    index = {n: i for i, n in enumerate(names)}
    truth = np.array([index[c] for c in categories])
    rank = np.argmax(order == truth[:, None], axis=1)
    return {"top1": float(np.mean(rank == 0)), "top5": float(np.mean(rank < 5))}


def fit_image_goals(
    cfg: ImageGoalConfig,
    sim: SimConfig,
    visual: VisualConfig,
    seed: int,
    data_dir: Path,
    encoder_dir: Path,
    out: Path,
    progress: bool = True,
) -> dict[str, Any]:
    """Fit the map on GOAT's train split of the benchmark at `data_dir` and write
    `<out>/image_goal/`, with the visual stream `visual` rendered at the sensor of `sim`; `out` is
    a copy of the encoder directory (or the encoder directory itself), so that the results of runs
    that read the encoder before stay valid. `seed` chooses the held-out train homes."""
    from softnav.policy.agents import load_frozen_encoder, resolve_encoder_dir

    cfg.check()
    source = resolve_encoder_dir(encoder_dir, "--encoder")
    if out.resolve() != source.resolve():
        if out.exists() and not (out / ENCODER_CONFIG).is_file():
            raise ImageGoalFitError(f"--out {out}: exists and is not a copy of the encoder; pass a new directory")
        if not out.exists():
            shutil.copytree(source, out, ignore=shutil.ignore_patterns("image_goal"))
    target = image_goal_dir(out)
    if (target / SUMMARY_NAME).is_file():
        return json.loads((target / SUMMARY_NAME).read_text())
    goals = read_split_image_goals(task_root(data_dir, "goat"), "train")
    if not goals:
        raise ImageGoalFitError(f"{task_root(data_dir, 'goat')}/train stores no image goals")
    start = time.perf_counter()
    text = load_frozen_encoder(source).text_encoder  # the MiniLM the encoder reads its goals with
    model = ImageGoalMap(VisualStream(visual), cfg, text.dim)
    with torch.no_grad():
        features = collect(goals, model, sim, data_dir, target / CACHE_SUBDIR, progress).astype(np.float64)
    categories = np.array([g.category for g in goals])
    names = sorted(set(categories.tolist()))
    states = name_states(text, names)
    targets = states[[names.index(c) for c in categories]]
    rows = [_Row(g.scene_id, i) for i, g in enumerate(goals)]
    fit_rows, held_rows = split_by_scene(rows, cfg.val_fraction, seed)
    fit_i = np.array([r.index for r in fit_rows])
    held_i = np.array([r.index for r in held_rows])
    scores = {}
    for penalty in cfg.ridges:
        mean, scale, weight, bias = fit_ridge(features[fit_i], targets[fit_i], penalty)
        predicted = ((features[held_i] - mean) / scale) @ weight + bias
        scores[str(penalty)] = retrieval(predicted, categories[held_i], names, states)
    best = max(cfg.ridges, key=lambda p: (scores[str(p)]["top1"], scores[str(p)]["top5"], p))
    model.set_map(*fit_ridge(features, targets, best))
    model.save_pretrained(target)
    held_names = sorted(set(categories[held_i].tolist()))
    summary = {
        "goals": len(goals),
        "homes": len({g.scene_id for g in goals}),
        "names": len(names),
        "held_out_homes": sorted({r.scene_id for r in held_rows}),
        "held_out_goals": len(held_i),
        "held_out_names": len(held_names),
        "chance_top1": 1.0 / len(names),
        # the most frequent train-home category, always guessed: what a map that ignores the image reaches
        "majority_top1": _majority(categories[fit_i], categories[held_i]),
        "held_out": scores,
        "chosen_ridge": best,
        "config": to_dict(cfg),
        "seconds": round(time.perf_counter() - start, 1),
    }
    (target / SUMMARY_NAME).write_text(json.dumps(summary, indent=2))
    shutil.rmtree(target / CACHE_SUBDIR, ignore_errors=True)
    return summary


@dataclass(frozen=True)
class _Row:
    scene_id: str
    index: int


def _majority(fit: np.ndarray, held: np.ndarray) -> float:
    values, counts = np.unique(fit, return_counts=True)
    return float(np.mean(held == values[np.argmax(counts)]))
