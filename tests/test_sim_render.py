"""Renderers: planar depth, instance ids and shading against box scenes measured by hand.

Every measured test runs on the embree ray caster and on the rasterising renderer (skipped, with
the reason, where this machine cannot make an EGL context); `test_sim_render_gl.py` compares the
two on a generated home.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from _gl import gl_or_skip
from _sim_boxes import WALL_COLOR, two_rooms

from softnav.geometry import Intrinsics, camera_to_world, depth_to_camera_points, transform_points
from softnav.sim.render import Renderer
from softnav.sim.render_gl import GLRenderer
from softnav.sim.scene_mesh import SceneMesh

FULL = Intrinsics(360, 640, math.radians(42.0))
SMALL = Intrinsics(90, 160, math.radians(42.0))


@pytest.fixture(scope="module", params=["embree", "gl"])
def renderer(request: pytest.FixtureRequest) -> Renderer | GLRenderer:
    if request.param == "gl":
        gl_or_skip()
        return GLRenderer(two_rooms())
    return Renderer(two_rooms())


def test_wall_depth_is_planar_distance(renderer: Renderer | GLRenderer) -> None:
    # room A's -z wall has its inner face at z = 0.05; a camera at z = 2.0 facing -z sees it 1.95 m away
    pose = camera_to_world(np.array([3.0, 0.0, 2.0]), 0.0, 0.0, 1.31)
    obs = renderer.render(pose, FULL)
    depth = obs["depth"][..., 0]
    band = depth[260:380]  # rows around the horizon: all wall, left edge to right edge
    assert np.allclose(band, 1.95, atol=1e-4), (band.min(), band.max())
    assert np.all(obs["semantic"][260:380] == 0)


def test_depth_back_projects_onto_the_geometry(renderer: Renderer | GLRenderer) -> None:
    pose = camera_to_world(np.array([2.0, 0.0, 3.4]), 0.0, math.radians(-30.0), 1.31)
    obs = renderer.render(pose, FULL)
    points = transform_points(pose, depth_to_camera_points(obs["depth"][..., 0], FULL))
    table = obs["semantic"] == 1
    assert table.sum() > 5000
    # the table (instance 1): top x, z in [1.6, 2.4], y in [0, 0.75]
    on_table = points[table]
    assert np.all((on_table[:, [0, 2]] > 1.6 - 1e-3) & (on_table[:, [0, 2]] < 2.4 + 1e-3))
    assert np.all((on_table[:, 1] > -1e-3) & (on_table[:, 1] < 0.75 + 1e-3))
    x, z = points[..., 0], points[..., 2]
    clear_floor = (obs["semantic"] == 0) & (x > 0.5) & (x < 3.5) & (z > 2.5)  # nothing but floor there
    assert clear_floor.sum() > 5000 and np.allclose(points[clear_floor][:, 1], 0.0, atol=2e-3)


def test_shading_is_not_flat(renderer: Renderer | GLRenderer) -> None:
    pose = camera_to_world(np.array([2.0, 0.0, 3.6]), math.radians(35.0), math.radians(-20.0), 1.31)
    obs = renderer.render(pose, FULL)
    rgb = obs["rgb"].astype(np.float64)
    assert np.all(rgb.sum(axis=-1) > 0)  # a closed room: every ray hits something
    points = transform_points(pose, depth_to_camera_points(obs["depth"][..., 0], FULL))
    floor = (obs["semantic"] == 0) & (np.abs(points[..., 1]) < 1e-3)
    near = floor & (obs["depth"][..., 0] < 1.8)
    far = floor & (obs["depth"][..., 0] > 3.0)
    assert near.sum() > 1000 and far.sum() > 1000
    assert rgb[near].mean() > rgb[far].mean() + 5  # one flat quad, darker with distance
    wall = (obs["semantic"] == 0) & (points[..., 1] > 1.0)
    front = wall & (np.abs(points[..., 2] - 0.05) < 1e-3)  # the -z wall
    side = wall & (np.abs(points[..., 0] - 0.05) < 1e-3)  # the -x wall, at another angle to the light
    assert front.sum() > 1000 and side.sum() > 1000
    ratio = rgb[..., 0] / WALL_COLOR[0]
    assert abs(ratio[front].mean() - ratio[side].mean()) > 0.05
    assert np.all(rgb[wall] <= np.asarray(WALL_COLOR) + 1)  # shading only darkens the albedo


def test_only_requested_outputs_with_habitat_shapes(renderer: Renderer | GLRenderer) -> None:
    pose = camera_to_world(np.array([2.0, 0.0, 3.0]), 0.0, 0.0, 1.31)
    obs = renderer.render(pose, SMALL)
    assert obs["rgb"].shape == (160, 90, 3) and obs["rgb"].dtype == np.uint8
    assert obs["depth"].shape == (160, 90, 1) and obs["depth"].dtype == np.float32
    assert obs["semantic"].shape == (160, 90) and obs["semantic"].dtype == np.int32
    assert set(renderer.render(pose, SMALL, rgb=False, semantic=False)) == {"depth"}
    only_ids = renderer.render(pose, SMALL, rgb=False, depth=False)
    assert set(only_ids) == {"semantic"} and np.array_equal(only_ids["semantic"], obs["semantic"])


def test_depth_clipping_and_misses(renderer: Renderer | GLRenderer) -> None:
    inside = camera_to_world(np.array([2.0, 0.0, 3.0]), 0.0, 0.0, 1.31)
    clipped = renderer.render(inside, SMALL, min_depth=0.5, max_depth=1.0)["depth"]
    assert clipped.max() == pytest.approx(1.0) and clipped.min() >= 0.5
    outside = camera_to_world(np.array([2.0, 0.0, 30.0]), math.pi, 0.0, 1.31)  # looking away from the home
    obs = renderer.render(outside, SMALL, max_depth=10.0)
    assert np.all(obs["depth"] == 10.0) and np.all(obs["semantic"] == 0) and np.all(obs["rgb"] == 0)


def test_threads_do_not_change_the_image() -> None:
    mesh = two_rooms()
    pose = camera_to_world(np.array([1.0, 0.0, 3.5]), math.radians(-40.0), math.radians(-10.0), 1.31)
    one, two = Renderer(mesh, threads=1), Renderer(mesh, threads=3)
    a, b = one.render(pose, SMALL), two.render(pose, SMALL)
    for key in a:
        assert np.array_equal(a[key], b[key]), key
    two.render(pose, SMALL)
    assert len(two._rays) == 1  # directions cached per intrinsics
    two.close()


def test_bad_inputs_raise_clear_errors(renderer: Renderer | GLRenderer) -> None:
    pose = camera_to_world(np.zeros(3), 0.0, 0.0, 1.31)
    with pytest.raises(ValueError, match="4x4"):
        renderer.render(np.eye(3), SMALL)
    skewed = pose.copy()
    skewed[:3, :3] *= 2.0
    with pytest.raises(ValueError, match="rotation"):
        renderer.render(skewed, SMALL)
    with pytest.raises(ValueError, match="min_depth"):
        renderer.render(pose, SMALL, min_depth=2.0, max_depth=1.0)
    with pytest.raises(ValueError, match="nothing"):
        renderer.render(pose, SMALL, rgb=False, depth=False, semantic=False)
    with pytest.raises(TypeError, match="Intrinsics"):
        renderer.render(pose, (90, 160, 0.7))  # type: ignore[arg-type]
    empty = SceneMesh(
        np.zeros((0, 3), np.float32),
        np.zeros((0, 3), np.int32),
        np.zeros((0, 3), np.uint8),
        np.zeros(0, np.uint8),
        np.zeros(0, np.int32),
    )
    with pytest.raises(ValueError, match="empty"):
        type(renderer)(empty)
