"""Speed of navigability, geodesic distance fields and the shortest-path follower.

On a 6-room home (the project's generator when it imports, else the tests' box home): the time
to build the NavGrid from the mesh, a fast-marching distance field (scikit-fmm, the one used)
against skimage's MCP_Geometric on the same grid with the error of each against Euclidean
distance in an open room, a cached geodesic query, and the follower's time per action over
random start/goal pairs.

    python benchmarks/geodesic.py [--out FILE] [--pairs N] [--seed S]

The last line of output is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
from skimage.graph import MCP_Geometric

from softnav.geometry import MapGrid
from softnav.sim.config import SimConfig
from softnav.sim.navigation import GreedyFollowerError, NavGrid, ShortestPathFollower

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _output import emit  # benchmarks/ is on sys.path when a script runs
from render import six_room_home  # the sibling benchmark's scene loader


def ms(fn, repeats: int) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return 1000.0 * (time.perf_counter() - start) / repeats


def open_room_errors(size_cells: int = 200) -> dict[str, float]:
    """Worst relative error against Euclidean distance in an empty square room, FMM vs MCP."""
    grid = MapGrid(0.0, 0.0, 0.05, size_cells, size_cells)
    free = np.ones(grid.shape, bool)
    nav = NavGrid(free, grid)
    goal = grid.cell_to_world(np.array([size_cells // 2, size_cells // 2]))
    cells = np.argwhere(free)
    centres = grid.cell_to_world(cells)
    euclid = np.hypot(centres[:, 0] - goal[0], centres[:, 2] - goal[2])
    far = euclid > 1.0
    fmm = nav.distance_field(goal)[cells[:, 0], cells[:, 1]]
    costs, _ = MCP_Geometric(np.ones(grid.shape), fully_connected=True).find_costs([(size_cells // 2, size_cells // 2)])
    mcp = costs[cells[:, 0], cells[:, 1]] * grid.resolution
    return {
        "fmm_max_rel_error_open_room": round(float(np.max(np.abs(fmm[far] - euclid[far]) / euclid[far])), 4),
        "mcp_max_rel_error_open_room": round(float(np.max(np.abs(mcp[far] - euclid[far]) / euclid[far])), 4),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--pairs", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.pairs < 1:
        parser.error(f"--pairs must be >= 1, got {args.pairs}")

    sim = SimConfig()
    mesh, source = six_room_home(args.seed)
    start = time.perf_counter()
    nav = NavGrid.from_mesh(mesh, sim.nav_cell, sim.agent_radius, sim.agent_height)
    build_ms = 1000.0 * (time.perf_counter() - start)
    rng = np.random.default_rng(args.seed)
    goals = [nav.random_point(rng) for _ in range(8)]
    counter = iter(range(10**9))

    def fresh_field() -> None:  # a new goal each call, so the cache never answers
        nav.field_cache_size = 0
        g = goals[next(counter) % len(goals)] + np.array([1e-6 * next(counter), 0.0, 0.0])
        nav.distance_field(g)

    field_ms = ms(fresh_field, 8)
    view_points = np.stack([nav.random_point(rng) for _ in range(40)])
    multi_ms = ms(
        lambda: (setattr(nav, "field_cache_size", 0), nav.distance_field(view_points + 1e-7 * next(counter))), 4
    )
    nav.field_cache_size = 32
    cost = np.where(nav.navigable, 1.0, np.inf)
    goal_cell = tuple(int(v) for v in nav.grid.world_to_cell(goals[0]))
    mcp_ms = ms(lambda: MCP_Geometric(cost, fully_connected=True).find_costs([goal_cell]), 4)
    nav.distance_field(goals[0])
    query_ms = ms(lambda: nav.geodesic_distance(goals[1], goals[0]), 50)

    follower = ShortestPathFollower(nav, sim.forward_step, math.radians(sim.turn_deg))
    steps, failures, elapsed = 0, 0, 0.0
    for _ in range(args.pairs):
        a, b = nav.random_point(rng), nav.random_point(rng)
        nav.distance_field(b)  # the field is built once per target; time the stepping
        t0 = time.perf_counter()
        try:
            steps += len(follower.find_path(a, float(rng.uniform(-math.pi, math.pi)), b))
        except GreedyFollowerError:  # counted and reported
            failures += 1
        elapsed += time.perf_counter() - t0
    results = {
        "benchmark": "geodesic",
        "scene": source,
        "grid": list(nav.grid.shape),
        "navigable_cells": int(nav.navigable.sum()),
        "navgrid_build_ms": round(build_ms, 1),
        "fmm_field_ms": round(field_ms, 2),
        "fmm_field_40_goals_ms": round(multi_ms, 2),
        "mcp_geometric_field_ms": round(mcp_ms, 2),
        "geodesic_query_cached_ms": round(query_ms, 3),
        "follower_ms_per_action": round(1000.0 * elapsed / max(steps, 1), 3),
        "follower_actions": steps,
        "follower_failures": failures,
        "load_average_1m": round(os.getloadavg()[0], 2),
        **open_room_errors(),
    }
    emit(results, args.out)


if __name__ == "__main__":
    main()
