"""Frontier detection on hand-made explored / obstacle grids."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from softnav import geometry
from softnav.mapping.config import MappingConfig
from softnav.mapping.frontiers import FrontierTracker, detect_frontiers, nearest_cell
from softnav.mapping.occupancy import OccupancyMap

GRID = geometry.MapGrid(origin_x=0.0, origin_z=0.0, resolution=0.05, rows=100, cols=120)


def room(explored_rows=(20, 60), explored_cols=(20, 60), open_side=True):
    """A 2 m square room: walls on three sides, the bottom (high rows) open to unknown space."""
    explored = np.zeros(GRID.shape, bool)
    obstacle = np.zeros(GRID.shape, bool)
    (r0, r1), (c0, c1) = explored_rows, explored_cols
    explored[r0:r1, c0:c1] = True
    obstacle[r0 - 1 : r1 + 1, c0 - 1] = True
    obstacle[r0 - 1 : r1 + 1, c1] = True
    obstacle[r0 - 1, c0 - 1 : c1 + 1] = True
    if not open_side:
        obstacle[r1, c0 - 1 : c1 + 1] = True
    return explored, obstacle


def make(explored, obstacle, **overrides) -> OccupancyMap:
    cfg = dataclasses.replace(MappingConfig(), **overrides)
    return OccupancyMap.from_arrays(cfg, GRID, 0.0, explored, obstacle)


def at(row: float, col: float) -> np.ndarray:
    return GRID.cell_to_world(np.array([row, col]), y=0.0)


def test_one_open_side_gives_one_frontier_with_known_extent_and_waypoint():
    occ = make(*room())
    frontiers = detect_frontiers(occ, at(40, 40))
    assert len(frontiers) == 1
    f = frontiers[0]
    # Row 59, minus the 3 cells at each end that lie within the agent's radius of a wall.
    assert sorted(map(tuple, f.cells.tolist())) == [(59, c) for c in range(23, 57)]
    assert f.extent == pytest.approx(34 * 0.05)
    assert np.allclose(f.centroid, at(59, 39.5))
    assert occ.navigable[tuple(GRID.world_to_cell(f.waypoint))]
    assert np.linalg.norm(f.waypoint - f.centroid) <= 0.05
    # Unknown area: every unknown cell within 1 m of a frontier cell, counted by brute force.
    unknown = np.argwhere(occ.unknown)
    gaps = np.sqrt(((unknown[:, None, :] - f.cells[None, :, :]) ** 2).sum(-1)).min(axis=1)
    assert f.unknown_area == pytest.approx(np.count_nonzero(gaps <= 20) * 0.05**2)
    assert f.unknown_area > 0.5


def test_closed_room_has_no_frontier_and_empty_map_has_none():
    assert detect_frontiers(make(*room(open_side=False)), at(40, 40)) == []
    empty = np.zeros(GRID.shape, bool)
    assert detect_frontiers(make(empty, empty), at(40, 40)) == []


def test_min_area_filter_drops_a_small_opening():
    explored, obstacle = room(open_side=False)
    obstacle[60, 38:49] = False  # an 11-cell gap; 3 cells at each side sit in the wall's inflation
    explored[60:62, 38:49] = True
    kept = detect_frontiers(make(explored, obstacle, frontier_min_area=0.01), at(40, 40))
    assert len(kept) == 1 and len(kept[0].cells) == 5
    assert detect_frontiers(make(explored, obstacle), at(40, 40)) == []  # 5 cells = 0.0125 m^2 < 0.02


def test_unreachable_frontier_is_dropped_and_order_is_by_distance():
    explored, obstacle = room()
    island_e, island_o = room(explored_rows=(20, 60), explored_cols=(75, 115))
    assert detect_frontiers(make(explored | island_e, obstacle | island_o), at(40, 40))[0].centroid[0] < 3.0
    assert len(detect_frontiers(make(explored | island_e, obstacle | island_o), at(40, 40))) == 1
    # Join the rooms with a corridor: both frontiers become reachable, nearest first.
    joined_e = explored | island_e
    joined_o = obstacle | island_o
    joined_o[28:52, 60:75] = False
    joined_e[28:52, 60:75] = True
    found = detect_frontiers(make(joined_e, joined_o), at(40, 95))
    assert len(found) == 2
    assert found[0].centroid[0] > found[1].centroid[0], "the right room's frontier is nearer"
    assert sorted(f.frontier_id for f in found) == [0, 1]


def test_visited_targets_retire_frontiers():
    occ = make(*room())
    f = detect_frontiers(occ, at(40, 40))[0]
    assert detect_frontiers(occ, at(40, 40), visited=[f.waypoint + np.array([0.3, 0, 0])]) == []
    assert len(detect_frontiers(occ, at(40, 40), visited=[f.waypoint + np.array([0.8, 0, 0])])) == 1


def test_agent_far_from_navigable_space_gets_no_frontiers():
    occ = make(*room())
    assert detect_frontiers(occ, at(90, 100)) == []
    assert len(detect_frontiers(occ, at(21, 21))) == 1, "a cell inside the inflation still seeds"


def test_tracker_keeps_ids_when_a_frontier_advances_and_retires_visited():
    tracker = FrontierTracker()
    first = tracker.update(make(*room()), at(40, 40))
    grown_e, grown_o = room(explored_rows=(20, 70))
    second = tracker.update(make(grown_e, grown_o), at(40, 40))
    assert [f.frontier_id for f in second] == [f.frontier_id for f in first]
    assert second[0].centroid[2] > first[0].centroid[2]
    tracker.mark_visited(second[0].waypoint)
    assert tracker.update(make(grown_e, grown_o), at(40, 40)) == []
    # A frontier far from every earlier one gets a fresh id.
    explored, obstacle = room(explored_rows=(20, 70))
    obstacle[19, 30:50] = False
    more = tracker.update(make(explored, obstacle), at(40, 40))
    assert [f.frontier_id for f in more] == [1]
    tracker.reset()
    assert tracker.visited == [] and [f.frontier_id for f in tracker.update(make(*room()), at(40, 40))] == [0]


def test_detection_is_deterministic():
    occ = make(*room())
    a, b = detect_frontiers(occ, at(40, 40)), detect_frontiers(occ, at(40, 40))
    assert [(f.frontier_id, f.waypoint.tolist(), f.cells.tolist()) for f in a] == [
        (f.frontier_id, f.waypoint.tolist(), f.cells.tolist()) for f in b
    ]


def test_nearest_cell_grows_its_window_and_breaks_ties_in_raster_order():
    mask = np.zeros((200, 200), bool)
    mask[5, 190] = True
    mask[150, 10] = True
    assert nearest_cell(mask, np.array([140.5, 20.5]), start_radius=2).tolist() == [150, 10]
    tie = np.zeros((9, 9), bool)
    tie[4, 2] = tie[4, 6] = True
    assert nearest_cell(tie, np.array([4.5, 4.5])).tolist() == [4, 2]
    assert nearest_cell(np.zeros((4, 4), bool), np.array([1.0, 1.0])) is None


def test_bad_inputs_raise_clear_errors():
    occ = make(*room())
    with pytest.raises(ValueError, match="agent_position"):
        detect_frontiers(occ, np.array([1.0, np.nan, 2.0]))
    with pytest.raises(ValueError, match="agent_position"):
        detect_frontiers(occ, np.zeros(2))
    with pytest.raises(ValueError, match=r"visited\[0\]"):
        detect_frontiers(occ, at(40, 40), visited=[np.zeros(5)])
    with pytest.raises(ValueError, match="OccupancyMap"):
        detect_frontiers(np.zeros((4, 4), bool), at(40, 40))
