"""Episode generation for one home: goals with view points, and starts at a range of distances.

As OVON does: every instance of a goal category is a goal; its view points are navigable floor
positions within `view_point_radius` of the object from which the object is visible (a ray
from the camera height to a point of the object hits that object first); an episode starts
at a navigable position from which the nearest view point is between `min_geodesic` and
`max_geodesic` metres away along the floor, so every goal is reachable by construction.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from softnav.sim.config import DatasetConfig, SimConfig
from softnav.sim.env import LoadedScene
from softnav.types import Pose

VIEW_POINT_STRIDE = 2  # candidate view points every 2 cells (10 cm): no gap wider than the 0.25 m success radius


def object_view_points(
    scene: LoadedScene, instance_id: int, center: np.ndarray, size: np.ndarray, sim: SimConfig, radius: float
) -> np.ndarray:
    """(V, 3) navigable floor points within `radius` of the object's footprint that see it."""
    nav = scene.nav
    grid = nav.grid
    half = np.asarray(size, dtype=np.float64) / 2.0
    lo = grid.world_to_cell(np.array([center[0] - half[0] - radius, 0.0, center[2] - half[2] - radius]))
    hi = grid.world_to_cell(np.array([center[0] + half[0] + radius, 0.0, center[2] + half[2] + radius]))
    rows = np.arange(max(lo[0], 0), min(hi[0] + 1, grid.rows), VIEW_POINT_STRIDE)
    cols = np.arange(max(lo[1], 0), min(hi[1] + 1, grid.cols), VIEW_POINT_STRIDE)
    if len(rows) == 0 or len(cols) == 0:
        return np.zeros((0, 3))
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    cells = np.stack([rr.ravel(), cc.ravel()], axis=-1)
    cells = cells[nav.navigable[cells[:, 0], cells[:, 1]]]
    points = grid.cell_to_world(cells, y=0.0)
    # distance from the footprint rectangle (0 inside it)
    dx = np.maximum(np.abs(points[:, 0] - center[0]) - half[0], 0.0)
    dz = np.maximum(np.abs(points[:, 2] - center[2]) - half[2], 0.0)
    points = points[np.hypot(dx, dz) <= radius]
    if len(points) == 0:
        return points
    eyes = points + np.array([0.0, sim.camera_height, 0.0])
    visible = np.zeros(len(points), dtype=bool)
    for target in _object_sample_points(center, size):
        directions = target[None, :] - eyes
        hit = scene.renderer.cast(eyes, directions)
        visible |= hit == instance_id
    return points[visible]


def _object_sample_points(center: np.ndarray, size: np.ndarray) -> np.ndarray:
    """The centre and the top of the box: what a camera must see to count the object as seen."""
    c = np.asarray(center, dtype=np.float64)
    s = np.asarray(size, dtype=np.float64)
    return np.array([c, c + np.array([0.0, 0.45 * s[1], 0.0])])


def scene_episodes(
    scene: LoadedScene, split: str, categories: list[str], sim: SimConfig, dataset: DatasetConfig, seed: int
) -> tuple[list[dict[str, Any]], dict[str, list[dict[str, Any]]]]:
    """OVON-layout episodes and goals_by_category of one home, for its goal `categories`."""
    spec = scene.spec
    scene_id = spec.scene_id
    goals_by_category: dict[str, list[dict[str, Any]]] = {}
    goal_points: dict[str, np.ndarray] = {}
    for category in categories:
        goals = []
        for obj in spec.objects:
            if obj.category != category:
                continue
            lo, hi = obj.bounds()
            views = object_view_points(scene, obj.instance_id, (lo + hi) / 2.0, hi - lo, sim, dataset.view_point_radius)
            if len(views) == 0:
                continue
            goals.append(
                {
                    "object_id": f"{category}_{obj.instance_id}",  # OVON's form: category, semantic id
                    "object_category": category,
                    "position": _rounded(obj.center),
                    "view_points": [{"agent_state": {"position": _rounded(v)}} for v in views],
                }
            )
        if goals:
            key = f"{scene_id}_{category}"
            goals_by_category[key] = goals
            goal_points[category] = np.asarray([v["agent_state"]["position"] for g in goals for v in g["view_points"]])
    usable = sorted(goal_points)
    episodes: list[dict[str, Any]] = []
    if not usable:
        return episodes, goals_by_category
    rng = np.random.default_rng(seed)
    nav = scene.nav
    free = np.argwhere(nav.navigable)
    order = [usable[i] for i in rng.permutation(len(usable))]  # every category once before repeats
    for index in range(dataset.episodes_per_home):
        category = order[index % len(order)]
        distances = nav.distance_field(goal_points[category])[free[:, 0], free[:, 1]]
        start_cells = free[(distances >= dataset.min_geodesic) & (distances <= dataset.max_geodesic)]
        if len(start_cells) == 0:
            continue
        pick = int(rng.integers(len(start_cells)))
        cell = start_cells[pick]
        start = nav.grid.cell_to_world(cell, y=0.0)
        yaw = float(rng.uniform(-math.pi, math.pi))
        episodes.append(
            {
                "episode_id": f"{scene_id}-{index:03d}",
                "scene_id": scene_id,
                "start_position": _rounded(start),
                "start_rotation": [round(v, 6) for v in Pose(tuple(start), yaw).rotation],  # type: ignore[arg-type]
                "object_category": category,
                "children_object_categories": [],
                "info": {"geodesic_distance": round(float(nav.geodesic_distance(start, goal_points[category])), 4)},
                "goals": [],
            }
        )
    return episodes, goals_by_category


def _rounded(values: Any) -> list[float]:
    return [round(float(v), 4) for v in values]
