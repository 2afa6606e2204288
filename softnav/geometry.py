"""The one place for frame conversions (docs/architecture.md §3).

World frame: Habitat's, y up, an agent at yaw 0 looks along -z. A scene file (a scanned home's
glb) may hold its vertices in another frame, its "stage frame", described as Habitat-Sim's scene
dataset configs describe it by the file's up and front directions (HM3D: z up, y front);
`stage_to_world` is the rotation into the world frame. Map frame: a 2D grid over
world x (columns) and z (rows). Episode frame: origin at the episode start, +y forward along
the start heading, +x to the right, in metres; the LM reads and writes it as ``"0.5, 3.2"``.
Nothing else in the project does index arithmetic on coordinates.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np


def wrap_angle(angle: float) -> float:
    """Wrap to (-pi, pi]."""
    return float(math.atan2(math.sin(angle), math.cos(angle)))


def forward_vector(yaw: float) -> np.ndarray:
    """World direction an agent at `yaw` faces (unit, on the floor plane)."""
    return np.array([-math.sin(yaw), 0.0, -math.cos(yaw)])


def right_vector(yaw: float) -> np.ndarray:
    """World direction to the agent's right."""
    return np.array([math.cos(yaw), 0.0, -math.sin(yaw)])


def yaw_of_direction(direction: np.ndarray) -> float:
    """The yaw that faces a world direction (its y component is ignored)."""
    return float(math.atan2(-direction[0], -direction[2]))


def camera_to_world(position: np.ndarray, yaw: float, tilt: float, camera_height: float) -> np.ndarray:
    """4x4 camera-to-world matrix (OpenGL camera axes) for a camera on an agent's base.

    `position` is the base on the floor; `tilt` > 0 looks up.
    """
    cy, sy = math.cos(yaw), math.sin(yaw)
    ct, st = math.cos(tilt), math.sin(tilt)
    rot_yaw = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    rot_tilt = np.array([[1.0, 0.0, 0.0], [0.0, ct, -st], [0.0, st, ct]])
    out = np.eye(4)
    out[:3, :3] = rot_yaw @ rot_tilt
    out[:3, 3] = np.asarray(position, dtype=np.float64) + np.array([0.0, camera_height, 0.0])
    return out


WORLD_UP = (0.0, 1.0, 0.0)  # Habitat-Sim's ESP_UP
WORLD_FRONT = (0.0, 0.0, -1.0)  # Habitat-Sim's ESP_FRONT


def _stage_basis(up: tuple[float, ...], front: tuple[float, ...], where: str) -> np.ndarray:
    """Columns (right, up, front) of a frame given by its up and front directions."""
    u, f = np.asarray(up, dtype=np.float64), np.asarray(front, dtype=np.float64)
    if u.shape != (3,) or f.shape != (3,) or not (np.all(np.isfinite(u)) and np.all(np.isfinite(f))):
        raise ValueError(f"{where}: up {list(up)} and front {list(front)} must be 3 finite numbers each")
    nu, nf = np.linalg.norm(u), np.linalg.norm(f)
    if nu < 1e-9 or nf < 1e-9:
        raise ValueError(f"{where}: up {list(up)} and front {list(front)} must be non-zero")
    u, f = u / nu, f / nf
    if abs(float(u @ f)) > 1e-6:
        raise ValueError(f"{where}: up {list(up)} and front {list(front)} must be perpendicular")
    return np.stack([np.cross(f, u), u, f], axis=1)


def stage_to_world(up: tuple[float, ...], front: tuple[float, ...], where: str = "stage frame") -> np.ndarray:
    """3x3 rotation taking a scene file's vertices into the world frame: its `up` to world up and
    its `front` to world front, as Habitat-Sim places a stage (CoordinateFrame::rotationFrameToWorld).

    Built from exact basis products, so axis-aligned frames (HM3D's) map coordinates exactly.
    """
    world = np.stack([np.cross(WORLD_FRONT, WORLD_UP), WORLD_UP, WORLD_FRONT], axis=1)
    return world @ _stage_basis(up, front, where).T


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a square-pixel camera described by its horizontal field of view."""

    width: int
    height: int
    hfov: float  # radians

    @property
    def focal(self) -> float:
        return (self.width / 2.0) / math.tan(self.hfov / 2.0)

    @property
    def vfov(self) -> float:
        return 2.0 * math.atan((self.height / 2.0) / self.focal)

    def ray_directions(self) -> np.ndarray:
        """(H, W, 3) camera-frame directions through pixel centres, with z = -1."""
        cols = (np.arange(self.width) + 0.5 - self.width / 2.0) / self.focal
        rows = (np.arange(self.height) + 0.5 - self.height / 2.0) / self.focal
        x, y = np.meshgrid(cols, -rows)
        return np.stack([x, y, -np.ones_like(x)], axis=-1)


def depth_to_camera_points(depth: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """(H, W, 3) camera-frame points from planar depth (distance along the optical axis)."""
    return intrinsics.ray_directions() * depth[..., None]


def transform_points(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to (..., 3) points."""
    return points @ matrix[:3, :3].T + matrix[:3, 3]


@dataclass(frozen=True)
class MapGrid:
    """A 2D grid over world x (columns) and z (rows). Cell (0, 0)'s corner is at the origin."""

    origin_x: float
    origin_z: float
    resolution: float
    rows: int
    cols: int

    @staticmethod
    def centered(center: np.ndarray, resolution: float, size_cells: int) -> MapGrid:
        half = size_cells * resolution / 2.0
        return MapGrid(float(center[0]) - half, float(center[2]) - half, resolution, size_cells, size_cells)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    def world_to_cell(self, points: np.ndarray) -> np.ndarray:
        """(..., 2) int (row, col) of world points (..., 3); may lie outside the grid."""
        points = np.asarray(points, dtype=np.float64)
        col = np.floor((points[..., 0] - self.origin_x) / self.resolution)
        row = np.floor((points[..., 2] - self.origin_z) / self.resolution)
        return np.stack([row, col], axis=-1).astype(np.int64)

    def cell_to_world(self, cells: np.ndarray, y: float = 0.0) -> np.ndarray:
        """(..., 3) world points at the centres of (..., 2) (row, col) cells."""
        cells = np.asarray(cells, dtype=np.float64)
        x = self.origin_x + (cells[..., 1] + 0.5) * self.resolution
        z = self.origin_z + (cells[..., 0] + 0.5) * self.resolution
        return np.stack([x, np.full_like(x, y), z], axis=-1)

    def in_bounds(self, cells: np.ndarray) -> np.ndarray:
        cells = np.asarray(cells)
        return (cells[..., 0] >= 0) & (cells[..., 0] < self.rows) & (cells[..., 1] >= 0) & (cells[..., 1] < self.cols)

    def area_of(self, n_cells: int | np.ndarray) -> float | np.ndarray:
        return n_cells * self.resolution**2


@dataclass(frozen=True)
class EpisodeFrame:
    """Origin at the episode start, +y forward along the start heading, +x to the right."""

    origin: tuple[float, float, float]
    yaw: float

    def to_episode(self, world: np.ndarray) -> np.ndarray:
        """(..., 2) episode (x right, y forward) of (..., 3) world points."""
        delta = np.asarray(world, dtype=np.float64) - np.asarray(self.origin)
        return np.stack([delta @ right_vector(self.yaw), delta @ forward_vector(self.yaw)], axis=-1)

    def to_world(self, xy: np.ndarray, floor_y: float | None = None) -> np.ndarray:
        """(..., 3) world points of (..., 2) episode coordinates, on the start's floor height."""
        xy = np.asarray(xy, dtype=np.float64)
        base = np.asarray(self.origin, dtype=np.float64).copy()
        if floor_y is not None:
            base[1] = floor_y
        return base + xy[..., :1] * right_vector(self.yaw) + xy[..., 1:2] * forward_vector(self.yaw)

    def heading_to_episode(self, yaw: float) -> float:
        """An agent yaw as an angle in the episode frame: 0 = facing +y, positive = to the left."""
        return wrap_angle(yaw - self.yaw)


class CoordinateParseError(ValueError):
    """The text is not a coordinate as `format_coordinate` writes it."""


_COORDINATE = re.compile(r"(-?\d{1,3}\.\d), (-?\d{1,3}\.\d)")


def format_coordinate(x: float, y: float) -> str:
    """Episode-frame coordinate as the LM reads and writes it: one decimal, ``"0.5, 3.2"``."""
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"cannot format a non-finite coordinate ({x}, {y})")
    if abs(x) >= 999.95 or abs(y) >= 999.95:
        raise ValueError(f"coordinate ({x:.1f}, {y:.1f}) is outside the formatter's range of ±999.9 m")

    def one(v: float) -> str:
        text = f"{v:.1f}"
        return "0.0" if text == "-0.0" else text

    return f"{one(x)}, {one(y)}"


def parse_coordinate(text: str) -> tuple[float, float]:
    """The inverse of `format_coordinate`; anything it would not write is an error with a reason."""
    stripped = text.strip()
    match = _COORDINATE.fullmatch(stripped)
    if match is None:
        raise CoordinateParseError(
            f"{text!r} is not a coordinate: expected two numbers with one decimal separated by ', ', e.g. '0.5, 3.2'"
        )
    return float(match.group(1)), float(match.group(2))
