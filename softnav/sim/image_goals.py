"""Image goals: views of one instance from a sampled camera, stored as GOAT-Bench stores them.

GOAT-Bench (after habitat-lab's instance-image navigation) keeps an image goal as the camera that
took it, not as pixels: `position` (the camera), `rotation` ([x, y, z, w]), `hfov` (degrees),
`image_dimensions` ([height, width]), `frame_coverage` (share of the frame's pixels that are the
instance) and `object_coverage` (share of the instance that the view shows). The goal image is
rendered from those parameters when the sub-task begins, as GOAT's image-goal sensor renders it.

A camera is sampled at one of the instance's view points, at the embodiment's camera height,
turned to face the instance's centre and tilted toward it (within the sensor's tilt range); it is
kept when both coverages reach their minimum. `object_coverage` is measured on a 3 x 3 x 3 lattice
of points over the instance's box: the share inside the frame whose ray from the camera reaches
the instance first.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from softnav.geometry import Intrinsics, yaw_of_direction
from softnav.sim.homes import HomeObject
from softnav.types import ImageGoal

_LATTICE = np.stack(np.meshgrid(*[np.array([-0.4, 0.0, 0.4])] * 3, indexing="ij"), axis=-1).reshape(-1, 3)


def camera_quaternion(yaw: float, tilt: float) -> tuple[float, float, float, float]:
    """Habitat's [x, y, z, w] of a camera turned by `yaw` about +y, then tilted by `tilt` about its +x."""
    cy, sy = math.cos(yaw / 2.0), math.sin(yaw / 2.0)
    cp, sp = math.cos(tilt / 2.0), math.sin(tilt / 2.0)
    return (cy * sp, sy * cp, -sy * sp, cy * cp)


def camera_matrix(position: Any, rotation: Any) -> np.ndarray:
    """4x4 camera-to-world matrix (OpenGL camera axes) of a position and [x, y, z, w] rotation."""
    x, y, z, w = (float(v) for v in rotation)
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if norm == 0:
        raise ValueError(f"image goal rotation {list(rotation)} is not a rotation (zero quaternion)")
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    out = np.eye(4)
    out[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    out[:3, 3] = np.asarray(position, dtype=np.float64)
    return out


def goal_intrinsics(goal: ImageGoal, width: int | None = None, height: int | None = None) -> Intrinsics:
    """The goal camera's intrinsics, at its stored size or at another (an agent's own sensor)."""
    stored_h, stored_w = goal.image_dimensions
    return Intrinsics(width or stored_w, height or stored_h, math.radians(goal.hfov))


def render_image_goal(renderer: Any, goal: ImageGoal, width: int, height: int) -> np.ndarray:
    """The goal's view (H x W x 3 uint8) from its stored camera at a sensor's size, as GOAT's
    image-goal sensor renders it: what an agent is given, and what the image-goal map is fitted on."""
    pose = camera_matrix(goal.position, goal.rotation)
    frame = renderer.render(pose, goal_intrinsics(goal, width, height), rgb=True, depth=False, semantic=False)
    return frame["rgb"]


def coverage(renderer: Any, obj: HomeObject, pose: np.ndarray, intrinsics: Intrinsics) -> tuple[float, float]:
    """(frame coverage, object coverage) of `obj` seen from camera `pose`."""
    frame = renderer.render(pose, intrinsics, rgb=False, depth=False, semantic=True)["semantic"]
    frame_share = float(np.mean(frame == obj.instance_id))
    lo, hi = obj.bounds()
    points = (lo + hi) / 2.0 + _LATTICE * (hi - lo)
    eye = pose[:3, 3]
    rays = points - eye
    local = rays @ pose[:3, :3]  # camera axes: x right, y up, -z forward
    ahead = local[:, 2] < 0
    half_w = math.tan(intrinsics.hfov / 2.0)
    half_h = math.tan(intrinsics.vfov / 2.0)
    depth = np.maximum(-local[:, 2], 1e-9)
    inside = ahead & (np.abs(local[:, 0] / depth) <= half_w) & (np.abs(local[:, 1] / depth) <= half_h)
    if not inside.any():
        return frame_share, 0.0
    hits = renderer.cast(np.broadcast_to(eye, rays[inside].shape), rays[inside])
    return frame_share, float(np.sum(hits == obj.instance_id) / len(points))


def sample_image_goals(
    renderer: Any,
    obj: HomeObject,
    view_points: np.ndarray,
    rng: np.random.Generator,
    count: int,
    camera_height: float,
    hfov_deg: float,
    dimensions: tuple[int, int],
    max_tilt_deg: float,
    min_frame_coverage: float,
    min_object_coverage: float,
    tries: int = 12,
) -> list[ImageGoal]:
    """Up to `count` image goals of `obj` from distinct view points that pass both coverages."""
    intrinsics = Intrinsics(dimensions[1], dimensions[0], math.radians(hfov_deg))
    centre = (obj.bounds()[0] + obj.bounds()[1]) / 2.0
    max_tilt = math.radians(max_tilt_deg)
    out: list[ImageGoal] = []
    for index in rng.permutation(len(view_points))[:tries]:
        eye = np.asarray(view_points[index], dtype=np.float64) + np.array([0.0, camera_height, 0.0])
        direction = centre - eye
        yaw = yaw_of_direction(direction)
        tilt = float(np.clip(math.atan2(direction[1], math.hypot(direction[0], direction[2])), -max_tilt, max_tilt))
        rotation = camera_quaternion(yaw, tilt)
        pose = camera_matrix(eye, rotation)
        frame_share, object_share = coverage(renderer, obj, pose, intrinsics)
        if frame_share < min_frame_coverage or object_share < min_object_coverage:
            continue
        out.append(
            ImageGoal(
                position=tuple(round(float(v), 4) for v in eye),  # type: ignore[arg-type]
                rotation=tuple(round(float(v), 6) for v in rotation),  # type: ignore[arg-type]
                hfov=float(hfov_deg),
                image_dimensions=(int(dimensions[0]), int(dimensions[1])),
                frame_coverage=round(frame_share, 4),
                object_coverage=round(object_share, 4),
            )
        )
        if len(out) >= count:
            break
    return out


def image_goal_record(goal: ImageGoal) -> dict[str, Any]:
    """An image goal as the format writes it."""
    return {
        "position": list(goal.position),
        "rotation": list(goal.rotation),
        "hfov": goal.hfov,
        "image_dimensions": list(goal.image_dimensions),
        "frame_coverage": goal.frame_coverage,
        "object_coverage": goal.object_coverage,
    }
