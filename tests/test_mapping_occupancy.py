"""Occupancy map from depth: analytic box-room depth, known geometry, bad inputs."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from softnav import geometry
from softnav.mapping.config import MappingConfig
from softnav.mapping.occupancy import OccupancyMap
from softnav.types import Frame

HFOV = math.radians(42.0)
W, H = 360, 640
CAMERA_HEIGHT = 1.31


def render_box_room(pose: np.ndarray, room_lo, room_hi, boxes=(), max_depth: float = 10.0, width=W, height=H):
    """Planar depth and instance ids, from inside an axis-aligned room with axis-aligned boxes."""
    rays = geometry.Intrinsics(width, height, HFOV).ray_directions().reshape(-1, 3)
    d = rays @ pose[:3, :3].T  # camera z = -1, so the ray parameter is planar depth
    o = pose[:3, 3]
    lo, hi = np.asarray(room_lo, float), np.asarray(room_hi, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d > 0, (hi - o) / d, np.where(d < 0, (lo - o) / d, np.inf))
    depth = t.min(axis=1)
    ids = np.zeros(len(depth), np.int32)
    for box_lo, box_hi, ident in boxes:
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (np.asarray(box_lo) - o) / d, (np.asarray(box_hi) - o) / d
        near = np.nanmax(np.minimum(t1, t2), axis=1)
        far = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (far >= near) & (near > 0) & (near < depth)
        depth, ids = np.where(hit, near, depth), np.where(hit, ident, ids)
    depth = np.minimum(depth, max_depth).astype(np.float32).reshape(height, width)
    ids = ids.reshape(height, width)
    rgb = np.stack([(ids * 37) % 256, (ids * 91) % 256, (ids * 53 + 40) % 256], -1).astype(np.uint8)
    return depth, ids, rgb


def frame_at(position, yaw=0.0, tilt=0.0, room_lo=(-10, 0, -3), room_hi=(10, 2.6, 10), boxes=()) -> Frame:
    pose = geometry.camera_to_world(np.asarray(position, float), yaw, tilt, CAMERA_HEIGHT)
    depth, ids, rgb = render_box_room(pose, room_lo, room_hi, boxes)
    return Frame(rgb=rgb, depth=depth, semantic=ids, camera_to_world=pose, hfov=HFOV)


def new_map(**overrides) -> OccupancyMap:
    cfg = dataclasses.replace(MappingConfig(), **overrides)
    return OccupancyMap(cfg, geometry.MapGrid.centered(np.zeros(3), 0.05, 240), floor_y=0.0)


def cell(occ: OccupancyMap, x: float, z: float) -> tuple[int, int]:
    r, c = occ.grid.world_to_cell(np.array([x, 0.0, z]))
    return int(r), int(c)


def test_flat_wall_gives_obstacles_at_its_distance_and_free_floor_before_it():
    occ = new_map()
    occ.update(frame_at((0.0, 0.0, 0.0)))  # wall at z = -3, 3 m ahead; other walls out of view
    rows, cols = np.nonzero(occ.obstacle)
    z = occ.grid.cell_to_world(np.stack([rows, cols], -1))[:, 2]
    assert len(z) > 20
    assert np.all(np.abs(z - (-3.0)) <= 0.05), "every obstacle cell lies on the wall"
    for dist in (0.5, 1.0, 2.0, 2.8):
        assert occ.explored[cell(occ, 0.0, -dist)], f"floor {dist} m ahead is explored"
    assert not occ.explored[cell(occ, 0.0, -3.2)] and occ.unknown[cell(occ, 0.0, -3.2)], "behind the wall is unknown"
    assert not occ.explored[cell(occ, 0.0, 1.0)], "behind the camera is unknown"
    assert not occ.explored[cell(occ, 2.5, -2.0)], "outside the 42 degree view is unknown"
    # Navigable keeps the agent's radius (0.17 m) plus half a cell clear of the wall.
    assert not occ.navigable[cell(occ, 0.0, -2.9)]
    assert occ.navigable[cell(occ, 0.0, -2.7)]
    assert not np.any(occ.explored & occ.obstacle)


def test_box_occludes_floor_behind_it():
    box = ((-0.3, 0.0, -1.7), (0.3, 0.8, -1.5))
    occ = new_map()
    occ.update(frame_at((0.0, 0.0, 0.0), boxes=[(box[0], box[1], 3)]))
    assert occ.obstacle[cell(occ, 0.0, -1.52)]
    assert occ.explored[cell(occ, 0.0, -1.0)]
    assert occ.unknown[cell(occ, 0.0, -2.5)], "the shadow behind the box stays unknown"
    assert occ.explored[cell(occ, 0.8, -2.5)], "beside the shadow the floor is seen"


def test_no_return_and_beyond_max_depth_carve_only_up_to_the_limit_and_mark_nothing():
    base = frame_at((0.0, 0.0, 0.0))
    for value in (0.0, 10.0, 25.0):
        occ = new_map(no_return_carve_range=2.0)
        occ.update(dataclasses.replace(base, depth=np.full_like(base.depth, value)))
        assert not occ.obstacle.any()
        assert occ.explored[cell(occ, 0.0, -1.8)]
        assert not occ.explored[cell(occ, 0.0, -2.2)]


def test_floor_below_clearance_is_not_an_obstacle_and_drops_are():
    occ = new_map()
    occ.update(frame_at((0.0, 0.0, 0.0), tilt=-math.radians(30), room_lo=(-10, 0, -10)))
    assert not occ.obstacle.any() and occ.explored.sum() > 500
    low = new_map()
    low.update(frame_at((0.0, 0.0, 0.0), tilt=-math.radians(30), room_lo=(-10, -0.5, -10)))  # floor 0.5 m down
    assert low.obstacle.sum() > 100
    off = new_map(drops_are_obstacles=False)
    off.update(frame_at((0.0, 0.0, 0.0), tilt=-math.radians(30), room_lo=(-10, -0.5, -10)))
    assert not off.obstacle.any()


def test_updates_accumulate_and_are_deterministic():
    frames = [frame_at((0.0, 0.0, 0.0), yaw=k * math.pi / 3) for k in range(6)]
    a, b = new_map(), new_map()
    for f in frames:
        a.update(f)
        b.update(f)
    assert np.array_equal(a.explored, b.explored) and np.array_equal(a.obstacle, b.obstacle)
    one = new_map()
    one.update(frames[0])
    assert a.explored.sum() > 3 * one.explored.sum()
    assert a.n_updates == 6


def test_depth_with_a_channel_axis_is_accepted():
    f = frame_at((0.0, 0.0, 0.0))
    a, b = new_map(), new_map()
    a.update(f)
    b.update(dataclasses.replace(f, depth=f.depth[..., None]))
    assert np.array_equal(a.explored, b.explored)


def test_from_arrays_builds_inflation():
    occ = new_map()
    explored = np.zeros(occ.grid.shape, bool)
    explored[100:140, 100:140] = True
    obstacle = np.zeros_like(explored)
    obstacle[120, 120] = True
    hand = OccupancyMap.from_arrays(occ.config, occ.grid, 0.0, explored, obstacle)
    assert not hand.navigable[120, 123] and hand.navigable[120, 124]
    assert not hand.explored[120, 120] and hand.obstacle[120, 120]
    with pytest.raises(ValueError, match="explored must be a bool array"):
        OccupancyMap.from_arrays(occ.config, occ.grid, 0.0, explored.astype(int), obstacle)


def _bad(frame: Frame, **changes) -> Frame:
    return dataclasses.replace(frame, **changes)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda f: _bad(f, depth=np.where(f.depth > 2, np.nan, f.depth).astype(np.float32)), "NaN or inf"),
        (lambda f: _bad(f, depth=np.full_like(f.depth, np.inf)), "NaN or inf"),
        (lambda f: _bad(f, depth=f.depth - 5.0), "negative"),
        (lambda f: _bad(f, depth=f.depth[0]), r"shape \(H, W\)"),
        (lambda f: _bad(f, depth=f.depth.astype(np.int32)), "float metres"),
        (lambda f: _bad(f, depth=np.zeros((0, 0), np.float32)), "empty"),
        (lambda f: _bad(f, depth=[[1.0]]), "numpy array"),
        (lambda f: _bad(f, camera_to_world=f.camera_to_world @ np.diag([2.0, 1, 1, 1])), "not a rigid"),
        (lambda f: _bad(f, camera_to_world=f.camera_to_world @ np.diag([-1.0, 1, 1, 1])), "not a rigid"),
        (lambda f: _bad(f, camera_to_world=np.vstack([f.camera_to_world[:3], [[0, 0, 1, 1]]])), "last row"),
        (lambda f: _bad(f, camera_to_world=f.camera_to_world[:3]), "4x4"),
        (lambda f: _bad(f, hfov=42.0), "radians"),
    ],
)
def test_bad_frames_raise_clear_errors_and_change_nothing(change, message):
    occ = new_map()
    good = frame_at((0.0, 0.0, 0.0))
    occ.update(good)
    before = (occ.explored.copy(), occ.obstacle.copy(), occ.n_updates)
    with pytest.raises(ValueError, match=message):
        occ.update(change(good))
    assert np.array_equal(occ.explored, before[0]) and np.array_equal(occ.obstacle, before[1])
    assert occ.n_updates == before[2]


def test_pose_jump_camera_below_floor_and_outside_grid_are_errors():
    occ = new_map(max_pose_jump=1.0)
    occ.update(frame_at((0.0, 0.0, 0.0)))
    occ.update(frame_at((0.25, 0.0, 0.0)))
    with pytest.raises(ValueError, match="max_pose_jump"):
        occ.update(frame_at((1.5, 0.0, 0.0)))
    free = new_map(max_pose_jump=0.0)
    free.update(frame_at((0.0, 0.0, 0.0)))
    free.update(frame_at((3.0, 0.0, 5.0)))  # disabled: no error
    below = OccupancyMap(occ.config, occ.grid, floor_y=2.0)
    with pytest.raises(ValueError, match="not above the floor"):
        below.update(frame_at((0.0, 0.0, 0.0)))
    with pytest.raises(ValueError, match="outside the map grid"):
        new_map().update(frame_at((8.0, 0.0, 0.0), room_lo=(-10, 0, -3), room_hi=(10, 2.6, 10)))
    with pytest.raises(ValueError, match="floor_y"):
        OccupancyMap(occ.config, occ.grid, floor_y=float("nan"))
