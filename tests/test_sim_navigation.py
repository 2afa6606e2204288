"""Navigability, geodesics and the shortest-path follower, against grids and box rooms built by hand."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from _sim_boxes import box, shell, six_rooms, two_rooms

from softnav.geometry import MapGrid
from softnav.sim.navigation import GreedyFollowerError, NavGrid, ShortestPathFollower
from softnav.sim.scene_mesh import OBJECT, SceneMesh
from softnav.types import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT


@pytest.fixture(scope="module")
def rooms() -> NavGrid:
    return NavGrid.from_mesh(two_rooms())


@pytest.fixture(scope="module")
def empty_rooms() -> NavGrid:
    return NavGrid.from_mesh(two_rooms(with_table=False))


def p(x: float, z: float) -> np.ndarray:
    return np.array([x, 0.0, z])


def navigable_span(nav: NavGrid, axis: int, at: float, other: float) -> tuple[float, float]:
    """Extent of navigable cell centres along world x (axis 0) or z (axis 2) on the line other = at."""
    centres = nav.grid.cell_to_world(np.argwhere(nav.navigable))
    line = centres[np.abs(centres[:, 2 - axis] - at) < nav.grid.resolution / 2]
    line = line[np.abs(line[:, axis] - other) < 2.0]
    return float(line[:, axis].min()), float(line[:, axis].max())


# --- navigability -------------------------------------------------------------------------


def test_erosion_by_agent_radius(empty_rooms: NavGrid) -> None:
    # room A's walls have inner faces at x = 0.05 and x = 3.95; clearance must be >= 0.17 m
    lo, hi = navigable_span(empty_rooms, axis=0, at=1.025, other=2.0)
    assert lo == pytest.approx(0.225, abs=0.011) and hi == pytest.approx(3.775, abs=0.011)
    # the 0.9 m doorway (z in [1.55, 2.45]) narrows to 0.9 - 2 x 0.17
    lo, hi = navigable_span(empty_rooms, axis=2, at=4.025, other=2.0)
    assert lo == pytest.approx(1.725, abs=0.011) and hi == pytest.approx(2.275, abs=0.011)
    wide = NavGrid.from_mesh(two_rooms(with_table=False), agent_radius=0.3)
    lo, _ = navigable_span(wide, axis=0, at=1.025, other=2.0)
    assert lo == pytest.approx(0.375, abs=0.011)


def test_walls_furniture_and_doorway(rooms: NavGrid) -> None:
    assert rooms.is_navigable(p(4.0, 2.0))  # in the doorway
    assert not rooms.is_navigable(p(4.0, 1.0))  # inside the wall
    assert not rooms.is_navigable(p(2.0, 2.0))  # under the table top
    assert not rooms.is_navigable(p(2.0, 1.45))  # 0.15 m from the table's edge
    assert rooms.is_navigable(p(2.0, 1.38))  # 0.22 m from it
    assert not rooms.is_navigable(p(-1.0, 2.0))  # outside the home: no floor
    many = rooms.is_navigable(np.array([[4.0, 0.0, 2.0], [2.0, 0.0, 2.0]]))
    assert many.tolist() == [True, False]


def _room_with(obstacle: list[SceneMesh]) -> NavGrid:
    walls = [
        box((-0.1, 0.0, -0.1), (0.0, 2.6, 4.1), (200, 200, 200), 2),
        box((4.0, 0.0, -0.1), (4.1, 2.6, 4.1), (200,) * 3, 2),
    ]
    walls += [
        box((0.0, 0.0, -0.1), (4.0, 2.6, 0.0), (200,) * 3, 2),
        box((0.0, 0.0, 4.0), (4.0, 2.6, 4.1), (200,) * 3, 2),
    ]
    return NavGrid.from_mesh(SceneMesh.concatenate(shell(0.0, 4.0, 0.0, 4.0) + walls + obstacle))


def test_tall_and_open_bottomed_objects_block_but_high_ones_do_not() -> None:
    cabinet = box(
        (1.0, 0.0, 1.0), (2.0, 2.2, 2.0), (90, 60, 40), OBJECT, 5
    )  # flush on the floor, taller than the agent
    open_bottom = box((2.5, 0.0, 2.5), (3.5, 2.0, 3.5), (90, 60, 40), OBJECT, 6)
    keep = np.ones(len(open_bottom.faces), bool)
    keep[4:6] = False  # drop the two bottom triangles
    open_bottom = SceneMesh(
        open_bottom.vertices,
        open_bottom.faces[keep],
        open_bottom.face_colors[keep],
        open_bottom.face_kind[keep],
        open_bottom.face_instance[keep],
    )
    lamp = box((2.6, 1.6, 0.6), (3.4, 1.8, 1.4), (250, 250, 200), OBJECT, 7)  # above the agent's 1.41 m
    shelf = box((0.6, 1.2, 2.6), (1.4, 1.3, 3.4), (250, 250, 200), OBJECT, 8)  # floating, below it
    nav = _room_with([cabinet, open_bottom, lamp, shelf])
    assert not nav.is_navigable(p(1.5, 1.5))
    assert not nav.is_navigable(p(3.0, 3.0))
    assert nav.is_navigable(p(3.0, 1.0))
    assert not nav.is_navigable(p(1.0, 3.0))


def test_snap_and_islands() -> None:
    closed = NavGrid.from_mesh(two_rooms(door=False, with_table=False))
    assert closed.islands.max() == 2
    assert closed.island_of(p(1.0, 1.0)) != closed.island_of(p(6.0, 1.0)) != 0
    assert closed.largest_island().sum() <= closed.navigable.sum()
    inside_wall = p(4.0, 1.0)
    snapped = closed.snap(inside_wall)
    assert closed.is_navigable(snapped) and 0.17 <= abs(snapped[0] - 4.0) <= 0.25
    assert np.allclose(closed.snap(p(1.0, 1.0)), p(1.0, 1.0))
    point = closed.random_point(np.random.default_rng(0))
    assert closed.is_navigable(point) and closed.largest_island()[tuple(closed.grid.world_to_cell(point))]


def test_snap_off_grid_is_remembered_per_island_and_handed_out_as_a_copy() -> None:
    closed = NavGrid.from_mesh(two_rooms(door=False, with_table=False))
    inside_wall = p(4.0, 1.0)
    left, right = closed.island_of(p(1.0, 1.0)), closed.island_of(p(6.0, 1.0))
    to_left, to_right = closed.snap(inside_wall, island=left), closed.snap(inside_wall, island=right)
    assert to_left[0] < 4.0 < to_right[0]  # the island is part of what is remembered
    to_left[:] = 99.0  # the caller's copy: the remembered answer is untouched
    fresh = NavGrid.from_mesh(two_rooms(door=False, with_table=False))
    assert np.array_equal(closed.snap(inside_wall, island=left), fresh.snap(inside_wall, island=left))
    assert np.array_equal(closed.snap(inside_wall, island=right), to_right)


# --- geodesics ----------------------------------------------------------------------------


def corridor() -> NavGrid:
    grid = MapGrid(0.0, 0.0, 0.05, 20, 400)
    free = np.zeros(grid.shape, bool)
    free[5:15, 2:398] = True
    return NavGrid(free, grid)


def test_straight_corridor_is_euclidean() -> None:
    nav = corridor()
    for x in (1.0, 4.0, 12.3, 19.0):
        assert nav.geodesic_distance(p(0.5, 0.5), p(x, 0.5)) == pytest.approx(x - 0.5, rel=0.01, abs=0.01)
    oblique = nav.geodesic_distance(p(0.53, 0.37), p(10.02, 0.61))
    assert oblique == pytest.approx(math.hypot(10.02 - 0.53, 0.61 - 0.37), rel=0.005)


def test_detour_around_a_wall() -> None:
    grid = MapGrid(0.0, 0.0, 0.05, 100, 100)
    free = np.ones(grid.shape, bool)
    free[:, [0, -1]] = free[[0, -1], :] = False
    free[:70, 49:51] = False  # a wall at x in [2.45, 2.55] from z = 0 to 3.5
    nav = NavGrid(free, grid)
    a, b = p(1.0, 1.0), p(4.0, 1.0)
    corner_a, corner_b = p(2.45, 3.5), p(2.55, 3.5)  # round the wall's end
    detour = np.linalg.norm(corner_a - a) + 0.1 + np.linalg.norm(b - corner_b)
    assert nav.geodesic_distance(a, b) == pytest.approx(detour, rel=0.03)


def test_unreachable_is_inf_and_fields_are_cached() -> None:
    closed = NavGrid.from_mesh(two_rooms(door=False, with_table=False))
    assert math.isinf(closed.geodesic_distance(p(1.0, 1.0), p(6.0, 1.0)))
    field = closed.distance_field(p(6.0, 1.0))
    assert np.isinf(field[closed.grid.world_to_cell(p(1.0, 1.0))[0], closed.grid.world_to_cell(p(1.0, 1.0))[1]])
    assert closed.distance_field(p(6.0, 1.0)) is field
    two_goals = closed.distance_field(np.array([[6.0, 0.0, 1.0], [1.0, 0.0, 3.0]]))
    assert closed.sample_field(two_goals, p(1.0, 1.0))[0] == pytest.approx(2.0, abs=0.02)
    with pytest.raises(ValueError, match="goals"):
        closed.distance_field(np.zeros((2, 2)))


# --- moving -------------------------------------------------------------------------------


def test_forward_moves_and_no_sliding(empty_rooms: NavGrid) -> None:
    start = p(1.0, 0.35)  # 0.125 m from the edge of navigable space at z = 0.225
    moved, collided = empty_rooms.try_forward(start, 0.0, 0.25)  # facing -z, into the wall
    assert collided and np.array_equal(moved, start)
    moved, collided = empty_rooms.try_forward(start, math.radians(30.0), 0.25)  # glancing: still no slide
    assert collided and np.array_equal(moved, start)
    moved, collided = empty_rooms.try_forward(start, math.pi, 0.25)  # away from the wall
    assert not collided and np.allclose(moved, p(1.0, 0.6))


def _reach(nav: NavGrid, start: np.ndarray, yaw: float, goal: np.ndarray) -> tuple[list[int], np.ndarray]:
    follower = ShortestPathFollower(nav)
    actions = follower.find_path(start, yaw, goal)
    pos = start.copy()
    seen = set()
    for action in actions:
        state = (round(pos[0], 6), round(pos[2], 6), round(math.remainder(yaw, math.tau), 6))
        assert state not in seen, "the follower revisited a state"
        seen.add(state)
        if action == MOVE_FORWARD:
            pos, collided = nav.try_forward(pos, yaw, 0.25)
            assert not collided
        elif action in (TURN_LEFT, TURN_RIGHT):
            yaw += math.radians(30.0) * (1 if action == TURN_LEFT else -1)
    return actions, pos


def test_follower_reaches_a_goal_through_the_doorway(rooms: NavGrid) -> None:
    start, goal = p(1.0, 3.5), p(6.5, 0.8)
    actions, end = _reach(rooms, start, 0.0, goal)
    assert actions[-1] == STOP and actions.count(STOP) == 1
    assert rooms.geodesic_distance(end, goal) <= 0.75 * 0.25 + 1e-9
    walked = 0.25 * actions.count(MOVE_FORWARD)
    assert walked <= 1.15 * rooms.geodesic_distance(start, goal) + 0.25
    pairs = list(itertools.pairwise(actions))
    assert (TURN_LEFT, TURN_RIGHT) not in pairs and (TURN_RIGHT, TURN_LEFT) not in pairs
    follower = ShortestPathFollower(rooms)
    assert follower.next_action_along(goal, 1.0, goal) == STOP


def test_follower_in_a_six_room_home() -> None:
    nav = NavGrid.from_mesh(six_rooms(seed=0))
    rng = np.random.default_rng(0)
    for _ in range(6):
        start, goal = nav.random_point(rng), nav.random_point(rng)
        actions, end = _reach(nav, start, float(rng.uniform(-math.pi, math.pi)), goal)
        assert actions[-1] == STOP and nav.geodesic_distance(end, goal) <= 0.1875 + 1e-9


def test_follower_raises_on_an_unreachable_goal() -> None:
    closed = NavGrid.from_mesh(two_rooms(door=False))
    follower = ShortestPathFollower(closed)
    with pytest.raises(GreedyFollowerError, match="unreachable"):
        follower.next_action_along(p(1.0, 3.5), 0.0, p(6.5, 0.8))
    with pytest.raises(GreedyFollowerError, match="unreachable"):
        follower.find_path(p(1.0, 3.5), 0.0, p(6.5, 0.8))


def test_search_fallback_commits_to_its_plan() -> None:
    nav = corridor()
    goal = p(10.0, 0.5)
    follower = ShortestPathFollower(nav)
    field = nav.distance_field(goal)
    start = p(1.0, 0.3)  # 0.05 m inside the corridor's -z edge, facing it: every move but along x collides
    here = float(nav.sample_field(field, start)[0])
    key = np.asarray(goal, dtype=np.float64).tobytes()
    first = follower._search(start, 0.0, field, here, key)
    assert first == TURN_RIGHT  # three right turns face +x; then a forward move lowers the distance
    assert follower._plan is not None and follower._plan.actions == [TURN_RIGHT, TURN_RIGHT, MOVE_FORWARD]
    yaw = 0.0
    for expected in (TURN_RIGHT, TURN_RIGHT, MOVE_FORWARD):
        yaw -= math.radians(30.0)
        if expected == MOVE_FORWARD:
            break
        assert follower.next_action_along(start, yaw, goal) == expected  # the plan, as committed
    assert follower.next_action_along(start, yaw, goal) == MOVE_FORWARD and follower._plan is None
    follower._search(start, 0.0, field, here, key)
    follower.next_action_along(p(2.0, 0.5), 0.0, goal)  # the agent is not where the plan expects it
    assert follower._plan is None
    trapped = NavGrid(np.pad(np.ones((3, 3), bool), 5), MapGrid(0.0, 0.0, 0.05, 13, 13))
    with pytest.raises(GreedyFollowerError, match="stuck"):
        ShortestPathFollower(trapped, goal_radius=0.01).next_action_along(p(0.3, 0.3), 0.0, p(0.33, 0.33))
