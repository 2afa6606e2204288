"""The agent's own occupancy / explored map, built from depth frames only.

Each update back-projects (a stride of) the depth pixels into the world, marks cells holding
points between the floor clearance and the agent's height as obstacles, and carves free space in
the floor plane: the frame's rays are binned by world azimuth around the camera, each bin is free
up to its nearest obstacle (or, with none, up to its farthest return), and every map cell inside
that visibility polygon becomes explored. Rays with no return (depth 0 or >= max_depth) carve
only up to `no_return_carve_range` and mark nothing. Obstacles are sticky: a cell once seen
blocked stays blocked (the homes are static), so `explored` and `obstacle` never overlap.

Frame handling (bad input raises ValueError naming the input):
- depth: (H, W) or (H, W, 1) float; NaN/inf or negative values are errors; 0 means no return.
- camera_to_world: finite 4x4 rigid transform (orthonormal rotation, det +1, last row 0 0 0 1),
  camera above `floor_y`, inside the map grid, and not more than `max_pose_jump` metres from the
  previous update's camera (a jump means a broken pose stream; build a new map per episode).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from softnav import geometry
from softnav.mapping.config import MappingConfig
from softnav.types import Frame

_RIGID_ATOL = 1e-4
_EYE3 = np.eye(3)
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def _det3(m: np.ndarray) -> float:
    """Determinant of a 3x3 matrix by cofactors (np.linalg.det's LAPACK call costs more than the sum)."""
    (a, b, c), (d, e, f), (g, h, i) = m.tolist()
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def validate_depth(depth: object, name: str = "frame.depth") -> np.ndarray:
    """(H, W) float depth in metres, or a ValueError saying what is wrong with it."""
    if not isinstance(depth, np.ndarray):
        raise ValueError(f"{name} must be a numpy array of metres, got {type(depth).__name__}")
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2:
        raise ValueError(f"{name} must have shape (H, W) or (H, W, 1), got {depth.shape}")
    if depth.size == 0:
        raise ValueError(f"{name} is empty (shape {depth.shape}); expected an image with pixels")
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"{name} must be float metres, got dtype {depth.dtype}")
    if not np.isfinite(depth).all():
        raise ValueError(f"{name} holds NaN or inf; expected finite metres (0 for no return)")
    if depth.min() < 0.0:
        raise ValueError(f"{name} holds negative values (min {float(depth.min()):.3f}); expected >= 0")
    return depth


def validate_camera_to_world(matrix: object, name: str = "frame.camera_to_world") -> np.ndarray:
    """The 4x4 float64 rigid camera-to-world transform, or a ValueError."""
    try:
        out = np.asarray(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a 4x4 numeric matrix, got {type(matrix).__name__}") from None
    if out.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 matrix, got shape {out.shape}")
    if not np.isfinite(out).all():
        raise ValueError(f"{name} holds NaN or inf")
    rotation = out[:3, :3]
    # np.allclose's test (rtol 1e-5) written out: this runs twice for every mapped frame
    gram_error = np.abs(rotation.T @ rotation - _EYE3) - (_RIGID_ATOL + 1e-5 * _EYE3)
    if gram_error.max() > 0 or _det3(rotation) < 0:
        raise ValueError(f"{name} is not a rigid transform: its 3x3 block is not a rotation (R^T R != I or det < 0)")
    if (np.abs(out[3] - _LAST_ROW) - (_RIGID_ATOL + 1e-5 * _LAST_ROW)).max() > 0:
        raise ValueError(f"{name} is not a rigid transform: last row is {out[3].tolist()}, expected [0, 0, 0, 1]")
    return out


def validate_hfov(hfov: object, name: str = "frame.hfov") -> float:
    """Horizontal field of view in radians, strictly between 0 and pi."""
    if isinstance(hfov, bool) or not isinstance(hfov, (int, float, np.floating)) or not (0.0 < hfov < math.pi):
        raise ValueError(f"{name} must be radians in (0, pi), got {hfov!r}")
    return float(hfov)


@functools.lru_cache(maxsize=16)
def camera_rays(width: int, height: int, hfov: float, stride: int) -> np.ndarray:
    """(3, N) float32 camera-frame rays (z = -1) of every `stride`-th pixel, row-major; cached."""
    rays = geometry.Intrinsics(width, height, hfov).ray_directions()
    offset = stride // 2
    out = np.ascontiguousarray(rays[offset::stride, offset::stride].reshape(-1, 3).T, dtype=np.float32)
    out.setflags(write=False)
    return out


def disk_offsets(radius_cells: float) -> np.ndarray:
    """(K, 2) integer (row, col) offsets whose centre lies within `radius_cells` of the origin."""
    r = math.floor(radius_cells)
    dr, dc = np.mgrid[-r : r + 1, -r : r + 1]
    keep = dr**2 + dc**2 <= radius_cells**2
    return np.stack([dr[keep], dc[keep]], axis=-1)


class OccupancyMap:
    """Explored / obstacle / navigable grids of one episode, updated frame by frame."""

    def __init__(self, config: MappingConfig, grid: geometry.MapGrid, floor_y: float) -> None:
        if not isinstance(grid, geometry.MapGrid) or grid.rows <= 0 or grid.cols <= 0 or grid.resolution <= 0:
            raise ValueError(f"grid must be a non-empty geometry.MapGrid with a positive resolution, got {grid!r}")
        if not math.isfinite(floor_y):
            raise ValueError(f"floor_y must be a finite height in metres, got {floor_y!r}")
        if not (0.0 <= config.floor_clearance < config.agent_height):
            raise ValueError(
                f"config needs 0 <= floor_clearance < agent_height, got {config.floor_clearance}, {config.agent_height}"
            )
        if config.pixel_stride < 1 or config.max_depth <= 0 or config.agent_radius < 0:
            raise ValueError("config needs pixel_stride >= 1, max_depth > 0 and agent_radius >= 0")
        self.config = config
        self.grid = grid
        self.floor_y = float(floor_y)
        self._explored = np.zeros(grid.shape, dtype=bool)
        self._obstacle = np.zeros(grid.shape, dtype=bool)
        self._inflated = np.zeros(grid.shape, dtype=bool)  # within agent radius of an obstacle
        # Half a cell of slack: an obstacle may lie anywhere inside its cell.
        self._inflate_offsets = disk_offsets(config.agent_radius / grid.resolution + 0.5)
        self._footprint_offsets = disk_offsets(config.agent_radius / grid.resolution)
        self.last_camera_position: np.ndarray | None = None
        self.n_updates = 0

    @classmethod
    def for_episode(cls, config: MappingConfig, start_position: np.ndarray, floor_y: float) -> OccupancyMap:
        """A `config.size_cells` square map at `config.resolution`, centred on the start position."""
        center = np.asarray(start_position, dtype=np.float64)
        grid = geometry.MapGrid.centered(center, config.resolution, config.size_cells)
        return cls(config, grid, floor_y)

    @classmethod
    def from_arrays(
        cls, config: MappingConfig, grid: geometry.MapGrid, floor_y: float, explored: np.ndarray, obstacle: np.ndarray
    ) -> OccupancyMap:
        """A map from given explored / obstacle grids (hand-made maps, a saved map's arrays)."""
        occ = cls(config, grid, floor_y)
        for name, array in (("explored", explored), ("obstacle", obstacle)):
            if not isinstance(array, np.ndarray) or array.dtype != bool or array.shape != grid.shape:
                got = (array.dtype, array.shape) if isinstance(array, np.ndarray) else type(array).__name__
                raise ValueError(f"{name} must be a bool array of shape {grid.shape}, got {got}")
        occ._explored = explored & ~obstacle
        occ._add_obstacles(grid.cell_to_world(np.argwhere(obstacle)))
        return occ

    # ----------------------------------------------------------------- views
    @property
    def explored(self) -> np.ndarray:
        """Cells seen as free floor (read-only view)."""
        return _readonly(self._explored)

    @property
    def obstacle(self) -> np.ndarray:
        """Cells holding a point between floor clearance and agent height (read-only view)."""
        return _readonly(self._obstacle)

    @property
    def inflated(self) -> np.ndarray:
        """Cells whose centre lies within the agent radius (plus half a cell) of an obstacle."""
        return _readonly(self._inflated)

    @property
    def navigable(self) -> np.ndarray:
        """Explored cells the agent's centre may occupy: not within its radius of an obstacle."""
        return self._explored & ~self._inflated

    @property
    def unknown(self) -> np.ndarray:
        """Cells neither explored nor obstacle."""
        return ~(self._explored | self._obstacle)

    # ---------------------------------------------------------------- update
    def update(self, frame: Frame) -> None:
        """Fuse one depth frame. Raises ValueError (and changes nothing) on a bad frame."""
        depth = validate_depth(frame.depth)
        pose = validate_camera_to_world(frame.camera_to_world)
        hfov = validate_hfov(frame.hfov)
        camera = pose[:3, 3]
        self._check_camera(camera)

        cfg = self.config
        stride = cfg.pixel_stride
        rays = camera_rays(depth.shape[1], depth.shape[0], hfov, stride)  # (3, N) float32
        d = depth[stride // 2 :: stride, stride // 2 :: stride].reshape(-1).astype(np.float32, copy=False)
        # World displacement per metre of planar depth; camera + dirs * d is
        # geometry.transform_points(pose, rays * d), kept per axis so masks stay cheap.
        dx, dy, dz = pose[:3, :3].astype(np.float32) @ rays
        planar = np.sqrt(dx * dx + dz * dz)  # floor-plane metres per metre of depth
        valid = (d > 0.0) & (d < cfg.max_depth)
        height = (camera[1] - self.floor_y) + dy * d
        is_obstacle = valid & (height > cfg.floor_clearance) & (height < cfg.agent_height)
        if cfg.drops_are_obstacles:
            is_obstacle |= valid & (height < -cfg.floor_clearance)
        is_floor = valid & (np.abs(height) <= cfg.floor_clearance)

        # Per-ray reach in the floor plane: the return's planar range, or the no-return limit.
        reach = np.where(valid, d, np.float32(min(cfg.no_return_carve_range, cfg.max_depth))) * planar
        n_bins = _azimuth_bins(depth.shape[1], hfov, stride)
        bins = _azimuth_bin(dx, dz, n_bins)
        free_range = np.zeros(n_bins, dtype=reach.dtype)  # ufunc.at is only fast when dtypes match
        np.maximum.at(free_range, bins, reach)
        hit_range = np.full(n_bins, np.inf, dtype=reach.dtype)
        np.minimum.at(hit_range, bins[is_obstacle], reach[is_obstacle])
        free_range = np.minimum(free_range, hit_range)
        # Floor seen beyond its bin's carve (under a table, past a chair) is free floor too.
        is_floor &= reach > free_range[bins]

        def world(mask: np.ndarray) -> np.ndarray:
            x, z = camera[0] + dx[mask] * d[mask], camera[2] + dz[mask] * d[mask]
            return np.stack([x, height[mask] + self.floor_y, z], axis=-1)

        self._carve(camera, free_range)
        self._mark_explored(world(is_floor))
        self._mark_footprint(camera)
        self._add_obstacles(world(is_obstacle))
        self.last_camera_position = camera.copy()
        self.n_updates += 1

    def check_camera(self, camera_to_world: np.ndarray) -> None:
        """The ValueError `update` would raise for this camera pose, if any (nothing changes)."""
        self._check_camera(validate_camera_to_world(camera_to_world)[:3, 3])

    def _check_camera(self, camera: np.ndarray) -> None:
        if camera[1] <= self.floor_y:
            raise ValueError(
                f"frame.camera_to_world puts the camera at y={camera[1]:.3f},"
                f" not above the floor at y={self.floor_y:.3f}"
            )
        if not bool(self.grid.in_bounds(self.grid.world_to_cell(camera))):
            raise ValueError(
                f"frame.camera_to_world puts the camera at x={camera[0]:.2f}, z={camera[2]:.2f}, outside the map grid"
            )
        jump_limit = self.config.max_pose_jump
        if self.last_camera_position is not None and jump_limit > 0:
            jump = float(np.hypot(*(camera - self.last_camera_position)[[0, 2]]))
            if jump > jump_limit:
                raise ValueError(
                    f"frame.camera_to_world: the camera moved {jump:.2f} m since the previous update, more than"
                    f" max_pose_jump={jump_limit} m; a pose stream this jumpy is broken (use a new map per episode)"
                )

    def _carve(self, camera: np.ndarray, free_range: np.ndarray) -> None:
        """Mark every cell inside the per-azimuth visibility polygon as explored."""
        n_bins = len(free_range)
        active = np.flatnonzero(free_range > 0)
        if len(active) == 0:
            return
        width = 2.0 * math.pi / n_bins
        edges = np.concatenate([active, active + 1]) * width - math.pi
        radii = np.concatenate([free_range[active], free_range[active]])
        corners = np.stack(
            [
                np.concatenate([camera[0] + radii * np.sin(edges), [camera[0]]]),
                np.zeros(len(edges) + 1),
                np.concatenate([camera[2] + radii * np.cos(edges), [camera[2]]]),
            ],
            axis=-1,
        )
        cells = self.grid.world_to_cell(corners)
        r0, c0 = np.maximum(cells.min(axis=0) - 1, 0)
        r1, c1 = np.minimum(cells.max(axis=0) + 2, self.grid.shape)
        if r0 >= r1 or c0 >= c1:
            return
        rows, cols = np.arange(r0, r1), np.arange(c0, c1)
        xs = self.grid.cell_to_world(np.stack([np.zeros_like(cols), cols], axis=-1))[:, 0] - camera[0]
        zs = self.grid.cell_to_world(np.stack([rows, np.zeros_like(rows)], axis=-1))[:, 2] - camera[2]
        dx, dz = np.broadcast_arrays(xs[None, :], zs[:, None])
        inside = np.hypot(dx, dz) <= free_range[_azimuth_bin(dx, dz, n_bins)]
        window = self._explored[r0:r1, c0:c1]
        window |= inside & ~self._obstacle[r0:r1, c0:c1]

    def _mark_explored(self, points: np.ndarray) -> None:
        """Cells of points seen on the floor are free, unless already known to be blocked."""
        if len(points) == 0:
            return
        cells = self.grid.world_to_cell(points)
        cells = cells[self.grid.in_bounds(cells)]
        keep = ~self._obstacle[cells[:, 0], cells[:, 1]]
        self._explored[cells[keep, 0], cells[keep, 1]] = True

    def _mark_footprint(self, camera: np.ndarray) -> None:
        """The agent stands here, so the disk it occupies is free floor."""
        cells = self.grid.world_to_cell(camera)[None, :] + self._footprint_offsets
        cells = cells[self.grid.in_bounds(cells)]
        keep = ~self._obstacle[cells[:, 0], cells[:, 1]]
        self._explored[cells[keep, 0], cells[keep, 1]] = True

    def _add_obstacles(self, points: np.ndarray) -> None:
        if len(points) == 0:
            return
        cells = self.grid.world_to_cell(points)
        cells = cells[self.grid.in_bounds(cells)]
        flat = cells[:, 0] * self.grid.cols + cells[:, 1]
        flat = np.unique(flat[~self._obstacle.reshape(-1)[flat]])  # only cells new to this update need work
        if len(flat) == 0:
            return
        new = np.stack([flat // self.grid.cols, flat % self.grid.cols], axis=-1)
        self._obstacle[new[:, 0], new[:, 1]] = True
        self._explored[new[:, 0], new[:, 1]] = False
        grown = (new[:, None, :] + self._inflate_offsets[None, :, :]).reshape(-1, 2)
        grown = grown[self.grid.in_bounds(grown)]
        self._inflated[grown[:, 0], grown[:, 1]] = True


def _azimuth_bins(width: int, hfov: float, stride: int) -> int:
    """Bins around the full circle, two sampled columns wide, so no bin inside the view is empty."""
    pitch = stride * hfov / width
    return max(8, int(2.0 * math.pi / (2.0 * pitch)))


def _azimuth_bin(dx: np.ndarray, dz: np.ndarray, n_bins: int) -> np.ndarray:
    azimuth = np.arctan2(dx, dz)
    return np.minimum(((azimuth + math.pi) * (n_bins / (2.0 * math.pi))).astype(np.int64), n_bins - 1)


def _readonly(array: np.ndarray) -> np.ndarray:
    view = array.view()
    view.setflags(write=False)
    return view
