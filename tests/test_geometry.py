import math

import numpy as np
import pytest

from softnav.geometry import (
    CoordinateParseError,
    EpisodeFrame,
    Intrinsics,
    MapGrid,
    camera_to_world,
    format_coordinate,
    forward_vector,
    parse_coordinate,
    right_vector,
    transform_points,
    yaw_of_direction,
)
from softnav.types import Pose


def test_yaw_zero_looks_along_minus_z_and_left_turns_are_positive():
    assert np.allclose(forward_vector(0.0), [0, 0, -1])
    assert np.allclose(right_vector(0.0), [1, 0, 0])
    # a quarter turn left faces -x
    assert np.allclose(forward_vector(math.pi / 2), [-1, 0, 0])
    assert yaw_of_direction(np.array([-1.0, 0, 0])) == pytest.approx(math.pi / 2)


def test_habitat_quaternion_round_trip():
    pose = Pose((1.0, 0.0, 2.0), 0.7)
    back = Pose.from_habitat(list(pose.position), pose.rotation)
    assert back.yaw == pytest.approx(0.7)
    with pytest.raises(ValueError, match="rotation about"):
        Pose.from_habitat([0, 0, 0], [0.5, 0.5, 0.5, 0.5])


def test_camera_matrix_points_camera_axes_into_world():
    m = camera_to_world(np.array([1.0, 0.0, 2.0]), math.pi / 2, 0.0, 1.31)
    # a point 1 m in front of the camera (camera -z) lies 1 m along the agent's forward
    p = transform_points(m, np.array([0.0, 0.0, -1.0]))
    assert np.allclose(p, [0.0, 1.31, 2.0])
    up = camera_to_world(np.zeros(3), 0.0, math.radians(30), 1.31)
    looking = transform_points(up, np.array([0.0, 0.0, -1.0])) - up[:3, 3]
    assert looking[1] > 0  # positive tilt looks up


def test_intrinsics_rays_span_the_field_of_view():
    intr = Intrinsics(360, 640, math.radians(42))
    rays = intr.ray_directions()
    assert rays.shape == (640, 360, 3)
    edge = math.atan(abs(rays[320, 0, 0]))
    assert edge == pytest.approx(math.radians(21), abs=math.radians(0.2))
    assert intr.vfov > intr.hfov  # portrait


def test_map_grid_round_trip():
    grid = MapGrid.centered(np.array([3.0, 0.0, -2.0]), 0.05, 480)
    cells = grid.world_to_cell(np.array([[3.0, 0.0, -2.0], [3.07, 0.0, -2.12]]))
    assert tuple(cells[0]) == (240, 240)
    back = grid.cell_to_world(cells)
    assert np.allclose(back[:, [0, 2]], [[3.025, -1.975], [3.075, -2.125]])


def test_episode_frame_is_right_and_forward_of_the_start():
    frame = EpisodeFrame((1.0, 0.0, 1.0), math.pi / 2)  # facing -x
    ahead = np.array([-1.0, 0.0, 1.0])  # 2 m along -x
    right = np.array([1.0, 0.0, 0.0])  # 1 m along -z is the right of a -x facing agent
    assert np.allclose(frame.to_episode(ahead), [0.0, 2.0])
    assert np.allclose(frame.to_episode(right), [1.0, 0.0])
    assert np.allclose(frame.to_world(frame.to_episode(ahead)), ahead)


@pytest.mark.parametrize("x,y,text", [(0.5, 3.2, "0.5, 3.2"), (-0.04, 12.25, "0.0, 12.2"), (-3.0, -0.96, "-3.0, -1.0")])
def test_formatter_and_parser_agree(x, y, text):
    assert format_coordinate(x, y) == text
    assert parse_coordinate(text) == pytest.approx((float(text.split(", ")[0]), float(text.split(", ")[1])))


@pytest.mark.parametrize("bad", ["0.5,3.2", "0.5, 3.25", "1, 2", "0.5 3.2", "x, y", "", "0.5, 3.2, 1.0", "+0.5, 1.0"])
def test_parser_rejects_what_the_formatter_never_writes(bad):
    with pytest.raises(CoordinateParseError, match="not a coordinate"):
        parse_coordinate(bad)


def test_formatter_rejects_non_finite_and_out_of_range():
    with pytest.raises(ValueError, match="non-finite"):
        format_coordinate(float("nan"), 0.0)
    with pytest.raises(ValueError, match="range"):
        format_coordinate(1000.0, 0.0)


def test_stage_to_world_turns_hm3d_s_z_up_files_upright_as_habitat_does():
    from softnav.geometry import stage_to_world

    hm3d = stage_to_world((0, 0, 1), (0, 1, 0))
    # the HM3D paper's own tools read a glb with trimesh as (x, -z, y) of Habitat's (x, y, z)
    habitat = np.array([[1.0, 2.0, 3.0], [-0.5, 0.1, 7.0]])
    file_xyz = np.stack([habitat[:, 0], -habitat[:, 2], habitat[:, 1]], axis=1)
    np.testing.assert_array_equal(file_xyz @ hm3d.T, habitat)
    np.testing.assert_array_equal(stage_to_world((0, 1, 0), (0, 0, -1)), np.eye(3))
    rng = np.random.default_rng(0)
    for _ in range(5):
        up = rng.normal(size=3)
        front = np.cross(up, rng.normal(size=3))
        r = stage_to_world(tuple(up), tuple(front))
        assert np.allclose(r @ r.T, np.eye(3)) and np.linalg.det(r) == pytest.approx(1.0)
        assert np.allclose(r @ (up / np.linalg.norm(up)), [0, 1, 0])
        assert np.allclose(r @ (front / np.linalg.norm(front)), [0, 0, -1])
    with pytest.raises(ValueError, match="perpendicular"):
        stage_to_world((0, 0, 1), (0, 1, 1))
