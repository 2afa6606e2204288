"""Yamauchi frontiers on the agent's own map: where explored free space meets the unknown.

A frontier cell is a navigable cell (explored, not within the agent's radius of an obstacle)
with an unknown 4-neighbour. Requiring navigable cells keeps the one-cell gaps a depth sensor
leaves in a wall seen at a grazing angle from turning the whole wall into frontiers. Cells are
grouped into 8-connected components; components under `frontier_min_area` are dropped, and the
rest are kept only if they touch the agent's own connected navigable space, each with a waypoint:
the cell of that space nearest the component's centroid.

`detect_frontiers` is a pure function of the map: its ids are the components' raster order, so
the same map gives the same ids. `FrontierTracker` carries ids across an episode's detections
(by shared cells, else by a nearby centroid) and remembers visited targets, which retire the
frontiers whose waypoint lies within `frontier_visited_radius` of one.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import ndimage

from softnav.mapping.occupancy import OccupancyMap
from softnav.types import Frontier

_EIGHT = np.ones((3, 3), dtype=bool)
_EXTENT_DIRECTIONS = np.stack(
    [np.cos(np.arange(16) * math.pi / 16), np.sin(np.arange(16) * math.pi / 16)], axis=0
)  # (2, 16): projecting on 16 directions gives the diameter to within 0.5 %
_SEED_RADIUS = 0.5  # metres: how far the agent may stand from its nearest navigable cell


def _as_position(value: object, name: str) -> np.ndarray:
    try:
        out = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a world position [x, y, z], got {value!r}") from None
    if out.shape != (3,) or not np.isfinite(out).all():
        raise ValueError(f"{name} must be a finite world position [x, y, z], got {value!r}")
    return out


def frontier_mask(navigable: np.ndarray, unknown: np.ndarray) -> np.ndarray:
    """Navigable cells with an unknown 4-neighbour (cells off the grid are not unknown)."""
    near_unknown = np.zeros_like(unknown)
    near_unknown[1:] |= unknown[:-1]
    near_unknown[:-1] |= unknown[1:]
    near_unknown[:, 1:] |= unknown[:, :-1]
    near_unknown[:, :-1] |= unknown[:, 1:]
    return navigable & near_unknown


def nearest_cell(mask: np.ndarray, target: np.ndarray, start_radius: int = 16) -> np.ndarray | None:
    """(row, col) of the True cell of `mask` nearest the (fractional) cell `target`, or None.

    Searches growing windows around the target, so a nearby answer costs a small window; ties
    go to the first cell in raster order, so the answer is deterministic.
    """
    rows, cols = mask.shape
    radius = max(1, start_radius)
    while True:
        r0, r1 = max(0, int(target[0]) - radius), min(rows, int(target[0]) + radius + 1)
        c0, c1 = max(0, int(target[1]) - radius), min(cols, int(target[1]) + radius + 1)
        found = np.argwhere(mask[r0:r1, c0:c1])
        covers_all = r0 == 0 and c0 == 0 and r1 == rows and c1 == cols
        if len(found):
            found += (r0, c0)
            d2 = ((found + 0.5 - target) ** 2).sum(axis=1)
            best = int(np.argmin(d2))
            # Anything outside the window is at least `radius` cells away.
            if covers_all or math.sqrt(d2[best]) <= radius:
                return found[best]
        elif covers_all:
            return None
        radius *= 2


def _reachable_space(navigable: np.ndarray, agent_cell: np.ndarray, seed_cells: float) -> np.ndarray | None:
    """The 8-connected navigable component holding the agent (or its nearest navigable cell)."""
    inside = 0 <= agent_cell[0] < navigable.shape[0] and 0 <= agent_cell[1] < navigable.shape[1]
    if inside and navigable[agent_cell[0], agent_cell[1]]:
        seed = agent_cell
    else:
        seed = nearest_cell(navigable, agent_cell + 0.5, start_radius=math.ceil(seed_cells))
        if seed is None or math.dist(seed + 0.5, agent_cell + 0.5) > seed_cells:
            return None
    labels, _ = ndimage.label(navigable, structure=_EIGHT)
    return labels == labels[seed[0], seed[1]]


def _extent_cells(cells: np.ndarray) -> float:
    """Diameter of a set of cells, in cells (a single cell is one cell long)."""
    projected = cells.astype(np.float64) @ _EXTENT_DIRECTIONS
    return float((projected.max(axis=0) - projected.min(axis=0)).max()) + 1.0


def _unknown_behind(occ: OccupancyMap, cells: np.ndarray, radius_cells: float) -> int:
    """Unknown cells within `radius_cells` of any of the frontier's cells."""
    pad = math.ceil(radius_cells) + 1
    r0, c0 = np.maximum(cells.min(axis=0) - pad, 0)
    r1, c1 = np.minimum(cells.max(axis=0) + pad + 1, occ.grid.shape)
    window = np.ones((r1 - r0, c1 - c0), dtype=bool)
    window[cells[:, 0] - r0, cells[:, 1] - c0] = False
    distance = ndimage.distance_transform_edt(window)
    unknown = ~(occ.explored[r0:r1, c0:c1] | occ.obstacle[r0:r1, c0:c1])
    return int(np.count_nonzero(unknown & (distance <= radius_cells)))


def detect_frontiers(
    occ: OccupancyMap, agent_position: np.ndarray, visited: list[np.ndarray] | None = None
) -> list[Frontier]:
    """Reachable frontiers of `occ`, nearest the agent first (ties by id).

    `visited` holds world targets already driven to; a frontier whose waypoint lies within
    `frontier_visited_radius` of one is retired. Positions are world [x, y, z]; distances are
    measured in the floor plane.
    """
    if not isinstance(occ, OccupancyMap):
        raise ValueError(f"occ must be an OccupancyMap, got {type(occ).__name__}")
    agent = _as_position(agent_position, "agent_position")
    targets = [_as_position(v, f"visited[{i}]") for i, v in enumerate(visited or [])]
    cfg, grid = occ.config, occ.grid

    explored = occ.explored
    any_rows, any_cols = np.flatnonzero(explored.any(axis=1)), np.flatnonzero(explored.any(axis=0))
    if len(any_rows) == 0:
        return []
    # Work on the explored bounding box (plus the one ring of cells a frontier needs) only.
    r0, r1 = max(0, any_rows[0] - 1), min(grid.rows, any_rows[-1] + 2)
    c0, c1 = max(0, any_cols[0] - 1), min(grid.cols, any_cols[-1] + 2)
    navigable = occ.navigable[r0:r1, c0:c1]
    unknown = occ.unknown[r0:r1, c0:c1]
    labels, n_labels = ndimage.label(frontier_mask(navigable, unknown), structure=_EIGHT)
    if n_labels == 0:
        return []
    sizes = np.bincount(labels.ravel(), minlength=n_labels + 1)
    big = np.flatnonzero(grid.area_of(sizes) >= cfg.frontier_min_area - 1e-12)
    big = big[big > 0]
    if len(big) == 0:
        return []
    offset = np.array([r0, c0])
    agent_cell = grid.world_to_cell(agent) - offset
    reach = _reachable_space(navigable, agent_cell, _SEED_RADIUS / grid.resolution)
    if reach is None:
        return []
    touching = np.bincount(labels[reach], minlength=n_labels + 1)

    frontiers: list[Frontier] = []
    slices = ndimage.find_objects(labels)
    for label in big:
        if touching[label] == 0:
            continue
        box = slices[label - 1]
        local = np.argwhere(labels[box] == label) + np.array([box[0].start, box[1].start])
        center = local.mean(axis=0)
        waypoint_cell = nearest_cell(reach, center + 0.5)
        if waypoint_cell is None:  # cannot happen while the frontier touches `reach`; kept for safety
            continue
        waypoint = grid.cell_to_world(waypoint_cell + offset, y=occ.floor_y)
        if any(math.hypot(*(waypoint - t)[[0, 2]]) <= cfg.frontier_visited_radius for t in targets):
            continue
        cells = (local + offset).astype(np.int32)
        frontiers.append(
            Frontier(
                frontier_id=len(frontiers),
                waypoint=waypoint,
                centroid=grid.cell_to_world(center + offset, y=occ.floor_y),
                extent=_extent_cells(local) * grid.resolution,
                unknown_area=float(
                    grid.area_of(_unknown_behind(occ, cells, cfg.frontier_unknown_radius / grid.resolution))
                ),
                cells=cells,
            )
        )
    return sort_frontiers(frontiers, agent)


def sort_frontiers(frontiers: list[Frontier], agent_position: np.ndarray) -> list[Frontier]:
    """Nearest waypoint (floor plane) first, ties by id."""
    agent = np.asarray(agent_position, dtype=np.float64)

    def key(f: Frontier) -> tuple[float, int]:
        return (round(math.hypot(*(f.waypoint - agent)[[0, 2]]), 9), f.frontier_id)

    return sorted(frontiers, key=key)


class FrontierTracker:
    """Frontiers of one episode with ids that persist across detections, and visited targets."""

    def __init__(self) -> None:
        self.visited: list[np.ndarray] = []
        self._previous: list[Frontier] = []
        self._next_id = 0

    def reset(self) -> None:
        """Forget everything (a new episode)."""
        self.visited.clear()
        self._previous = []
        self._next_id = 0

    def mark_visited(self, target: np.ndarray) -> None:
        """Remember a world target the agent drove to; frontiers near it retire."""
        self.visited.append(_as_position(target, "target").copy())

    def update(self, occ: OccupancyMap, agent_position: np.ndarray) -> list[Frontier]:
        """Detect frontiers, keeping the id of the previous frontier each one continues."""
        found = detect_frontiers(occ, agent_position, self.visited)
        match_radius = occ.config.frontier_match_radius
        n_cols = occ.grid.cols
        prev_flat = np.concatenate(
            [f.cells[:, 0].astype(np.int64) * n_cols + f.cells[:, 1] for f in self._previous] + [np.zeros(0, np.int64)]
        )
        prev_owner = np.concatenate(
            [np.full(len(f.cells), k) for k, f in enumerate(self._previous)] + [np.zeros(0, np.int64)]
        )
        order = np.argsort(prev_flat, kind="stable")
        prev_flat, prev_owner = prev_flat[order], prev_owner[order]

        # Candidate (new, previous) pairs: shared cells first, then nearby centroids.
        pairs: list[tuple[int, float, int, int]] = []
        for i, f in enumerate(found):
            flat = f.cells[:, 0].astype(np.int64) * n_cols + f.cells[:, 1]
            overlap = np.zeros(len(self._previous), dtype=np.int64)
            if len(prev_flat):
                idx = np.minimum(np.searchsorted(prev_flat, flat), len(prev_flat) - 1)
                owners = prev_owner[idx[prev_flat[idx] == flat]]
                overlap = np.bincount(owners, minlength=len(self._previous))
            for k, p in enumerate(self._previous):
                gap = math.hypot(*(f.centroid - p.centroid)[[0, 2]])
                if overlap[k] > 0 or gap <= match_radius:
                    pairs.append((-int(overlap[k]), round(gap, 9), i, k))
        pairs.sort()
        new_ids: dict[int, int] = {}
        taken: set[int] = set()
        for _, _, i, k in pairs:
            if i not in new_ids and k not in taken:
                new_ids[i] = self._previous[k].frontier_id
                taken.add(k)
        out = []
        for i, f in enumerate(found):
            if i not in new_ids:
                new_ids[i] = self._next_id
                self._next_id += 1
            out.append(dataclasses.replace(f, frontier_id=new_ids[i]))
        self._previous = out
        return sort_frontiers(out, _as_position(agent_position, "agent_position"))
