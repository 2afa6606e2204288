"""Synthetic decision lists built from real `Frontier` / `SceneObject`s (shared by the encoder tests).

Each category has its own colour and box shape, so an object's look tells its name; the goal is
an object in view on half the decisions; the frontier with the most unknown area behind it is
the one toward the (hidden) goal and is labelled best.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from softnav.encoders.config import FeatureConfig
from softnav.encoders.features import scene_features
from softnav.geometry import EpisodeFrame, MapGrid
from softnav.teacher.decision_lists import DecisionListWriter, DecisionRecord
from softnav.types import Frontier, Pose, SceneObject

CATEGORIES = ("chair", "sofa", "bed", "toilet", "sink", "plant")
_COLORS = np.array([[200, 40, 40], [40, 200, 40], [40, 40, 200], [220, 220, 220], [200, 200, 40], [40, 200, 200]])
_SIZES = np.array(
    [[0.5, 0.9, 0.5], [2.0, 0.8, 0.9], [2.0, 0.6, 1.6], [0.4, 0.8, 0.7], [0.6, 0.3, 0.5], [0.3, 1.2, 0.3]]
)
SMALL_FEATURES = FeatureConfig(points_per_object=32, crop_size=16, crop_resolution=0.1, crop_channels=2)
# every synthetic episode starts here (an episode-frame encoder reads positions in this frame)
SYNTHETIC_FRAME = EpisodeFrame((1.0, 0.0, -2.0), 0.5)


def make_object(rng: np.random.Generator, object_id: int, category: int, pose: Pose) -> SceneObject:
    centre = np.asarray(pose.position) + np.array([rng.uniform(-5, 5), 0.0, rng.uniform(-5, 5)])
    size = _SIZES[category] * rng.uniform(0.85, 1.15)
    centre[1] = size[1] / 2
    n = int(rng.integers(20, 80))
    points = centre + (rng.random((n, 3)) - 0.5) * size
    colors = np.clip(_COLORS[category] + rng.normal(0, 15, (n, 3)), 0, 255).astype(np.uint8)
    return SceneObject(object_id, object_id + 100, points.astype(np.float32), colors, points.min(0), points.max(0))


def make_frontier(rng: np.random.Generator, frontier_id: int, pose: Pose, unknown: float) -> Frontier:
    wp = np.asarray(pose.position) + np.array([rng.uniform(-6, 6), 0.0, rng.uniform(-6, 6)])
    return Frontier(frontier_id, wp, wp + rng.normal(0, 0.2, 3) * [1, 0, 1], float(rng.uniform(0.5, 3)), unknown)


def make_record(
    rng: np.random.Generator, scene: str, episode: str, step: int, feats: FeatureConfig, with_frame: bool = True
) -> DecisionRecord:
    pose = Pose((float(rng.uniform(-3, 3)), 0.0, float(rng.uniform(-3, 3))), float(rng.uniform(-np.pi, np.pi)))
    goal = int(rng.integers(len(CATEGORIES)))
    others = [c for c in range(len(CATEGORIES)) if c != goal]
    cats = list(rng.choice(others, size=int(rng.integers(2, 6))))
    visible = bool(rng.random() < 0.5)
    if visible:
        cats.insert(int(rng.integers(len(cats) + 1)), goal)
    objects = [make_object(rng, i, int(c), pose) for i, c in enumerate(cats)]
    unknown = rng.uniform(0.5, 6.0, int(rng.integers(3, 7)))
    frontiers = [make_frontier(rng, i, pose, float(u)) for i, u in enumerate(unknown)]
    grid = MapGrid.centered(np.asarray(pose.position), 0.1, 160)
    maps = np.stack([rng.random(grid.shape) < 0.2, rng.random(grid.shape) < 0.6])
    target = cats.index(goal) if visible else -1
    features = scene_features(frontiers, objects, maps, grid, pose, feats, SYNTHETIC_FRAME if with_frame else None)
    return DecisionRecord(
        episode_id=episode, scene_id=scene, step=step, instruction=f"find the {CATEGORIES[goal]}",
        category=CATEGORIES[goal], strategy="synthetic", features=features,
        best_frontier=int(np.argmax(unknown)), target_object=target, is_object_decision=visible,
        object_categories=[CATEGORIES[c] for c in cats],
    )  # fmt: skip


def write_synthetic(
    directory: Path, n_scenes: int, decisions_per_scene: int, seed: int = 0, feats: FeatureConfig = SMALL_FEATURES
) -> list[DecisionRecord]:
    """Write a decision list (two episodes per scene) and return the records in write order."""
    rng = np.random.default_rng(seed)
    records = []
    with DecisionListWriter(directory, feats, episodes_per_shard=3) as writer:
        for s in range(n_scenes):
            for e in range(2):
                episode = f"scene{s}-ep{e}"
                for step in range(decisions_per_scene // 2):
                    record = make_record(rng, f"scene{s}", episode, step, feats)
                    writer.add(record)
                    records.append(record)
                writer.end_episode(episode)
    return records
