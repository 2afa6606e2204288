"""Entity lists -> fixed-size arrays for the scene encoder (and for the decision-list files).

Pure functions. Everything geometric is expressed in the agent's egocentric frame at decision
time: axis 0 = right, axis 1 = up (height above the agent's floor), axis 2 = forward, metres,
computed with `geometry.EpisodeFrame` anchored at the agent's pose (the one place for frame
conversions). World positions are kept alongside so `SceneTokens` can report them.

Per object (`OBJECT_BOX_DIM` = 7): box centre (right, up, forward), box size (3), floor distance;
and up to `points_per_object` points as (right, up, forward) offsets from the box centre plus
RGB in [0, 1] (6 numbers each), subsampled by even striding so the result does not depend on the
object's position in the list. Per frontier (`FRONTIER_DIM` = 9): waypoint (right, up,
forward), floor distance, extent, unknown area behind it, centroid (right, up, forward); and a
`crop_size`^2 crop of the occupancy maps around the waypoint, sampled on an egocentric grid
(rows run forward -> back, columns left -> right) so "ahead" is always up in the crop.

The episode frame the agent's coordinates are written in (`geometry.EpisodeFrame`) travels with
the features when it is known, so an encoder with an episode-frame position encoding can place
every entity where the LM must write it (`collate` turns the world positions into episode-frame
(x, y); NaN where the frame is unknown).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from softnav.encoders.config import FeatureConfig
from softnav.geometry import EpisodeFrame, MapGrid, forward_vector, right_vector
from softnav.types import Frontier, Pose, SceneObject

OBJECT_BOX_DIM = 7
FRONTIER_DIM = 9
POINT_DIM = 6


@dataclass
class SceneFeatures:
    """One decision's entities as arrays (unpadded across entities)."""

    object_points: np.ndarray  # (No, P, 6) float32, zero where masked
    object_point_mask: np.ndarray  # (No, P) bool
    object_box: np.ndarray  # (No, 7) float32
    object_positions: np.ndarray  # (No, 3) float64 world box centres
    object_ids: np.ndarray  # (No,) int64
    frontier_feats: np.ndarray  # (Nf, 9) float32
    frontier_crops: np.ndarray  # (Nf, C, S, S) uint8 in {0, 1}
    frontier_positions: np.ndarray  # (Nf, 3) float64 world waypoints
    frontier_ids: np.ndarray  # (Nf,) int64
    episode_frame: EpisodeFrame | None = None  # the frame the LM writes coordinates in, when known

    @property
    def n_objects(self) -> int:
        return int(self.object_box.shape[0])

    @property
    def n_frontiers(self) -> int:
        return int(self.frontier_feats.shape[0])


@dataclass
class SceneBatch:
    """A padded batch of `SceneFeatures` as torch tensors (masks True on real entries)."""

    object_points: torch.Tensor  # (B, No, P, 6)
    object_point_mask: torch.Tensor  # (B, No, P)
    object_box: torch.Tensor  # (B, No, 7)
    object_mask: torch.Tensor  # (B, No)
    frontier_feats: torch.Tensor  # (B, Nf, 9)
    frontier_crops: torch.Tensor  # (B, Nf, C, S, S) float
    frontier_mask: torch.Tensor  # (B, Nf)
    object_episode_xy: torch.Tensor  # (B, No, 2) episode-frame (x right, y forward) metres; NaN: frame unknown
    frontier_episode_xy: torch.Tensor  # (B, Nf, 2)

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> SceneBatch:
        """On `device`; with `dtype`, the floating-point fields in it (masks stay bool)."""
        fields = (getattr(self, f) for f in self.__dataclass_fields__)
        return SceneBatch(*(t.to(device, dtype) if dtype is not None and t.is_floating_point() else t.to(device)
                            for t in fields))  # fmt: skip


def _egocentric(points: np.ndarray, pose: Pose) -> np.ndarray:
    """(..., 3) world -> (..., 3) (right, up, forward) relative to the agent's base."""
    points = np.asarray(points, dtype=np.float64)
    planar = EpisodeFrame(pose.position, pose.yaw).to_episode(points)
    up = points[..., 1] - pose.position[1]
    return np.stack([planar[..., 0], up, planar[..., 1]], axis=-1)


def _egocentric_offsets(vectors: np.ndarray, pose: Pose) -> np.ndarray:
    """Direction vectors (..., 3) in world axes -> (right, up, forward) axes (no translation)."""
    right, fwd = right_vector(pose.yaw), forward_vector(pose.yaw)
    return np.stack([vectors @ right, vectors[..., 1], vectors @ fwd], axis=-1)


def _egocentric_extent(size: np.ndarray, pose: Pose) -> np.ndarray:
    """Extent along (right, up, forward) of a world-axis-aligned box of `size`."""
    axes = np.abs(np.stack([right_vector(pose.yaw), np.array([0.0, 1.0, 0.0]), forward_vector(pose.yaw)]))
    return axes @ size


def _require(array: np.ndarray, shape_tail: tuple[int, ...], what: str) -> np.ndarray:
    array = np.asarray(array)
    if array.ndim != len(shape_tail) + 1 or tuple(array.shape[1:]) != shape_tail:
        raise ValueError(f"{what} must have shape (n, {', '.join(map(str, shape_tail))}), got {array.shape}")
    return array


def object_features(
    objects: list[SceneObject], pose: Pose, cfg: FeatureConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Points, point mask, box features, world centres and ids of the agent's objects.

    The geometry runs once over every object's points together (one call per decision, not one
    per object): the same element-wise arithmetic, so the same numbers as object by object."""
    n, cap = len(objects), cfg.points_per_object
    points = np.zeros((n, cap, POINT_DIM), np.float32)
    mask = np.zeros((n, cap), bool)
    box = np.zeros((n, OBJECT_BOX_DIM), np.float32)
    ids = np.array([obj.object_id for obj in objects], np.int64)
    if not n:
        return points, mask, box, np.zeros((0, 3), np.float64), ids
    kept_points, kept_colors = [], []
    for obj in objects:
        pts = _require(obj.points, (3,), f"object {obj.object_id} points")
        cols = _require(obj.colors, (3,), f"object {obj.object_id} colors")
        if len(pts) != len(cols):
            raise ValueError(f"object {obj.object_id} has {len(pts)} points but {len(cols)} colors")
        if len(pts) > cap:
            keep = np.linspace(0, len(pts) - 1, cap).round().astype(np.int64)
            pts, cols = pts[keep], cols[keep]
        kept_points.append(pts)
        kept_colors.append(cols)
    centres = np.stack([np.asarray(obj.center, np.float64) for obj in objects])
    sizes = np.stack([np.asarray(obj.size, np.float64) for obj in objects])
    counts = np.array([len(pts) for pts in kept_points])
    slots = np.arange(cap)[None, :] < counts[:, None]  # (n, cap): row-major order = concatenation order
    flat = np.concatenate(kept_points).astype(np.float64) - np.repeat(centres, counts, axis=0)
    points[slots, :3] = _egocentric_offsets(flat, pose)
    points[slots, 3:] = np.concatenate(kept_colors).astype(np.float32) / 255.0
    mask[slots] = True
    ego = _egocentric(centres, pose)
    extent = np.abs(np.stack([right_vector(pose.yaw), np.array([0.0, 1.0, 0.0]), forward_vector(pose.yaw)]))
    box[:, :3] = ego
    box[:, 3:6] = (extent @ sizes.T).T
    box[:, 6] = np.hypot(ego[:, 0], ego[:, 2])
    return points, mask, box, centres, ids


def occupancy_crop(maps: np.ndarray, grid: MapGrid, center: np.ndarray, pose: Pose, cfg: FeatureConfig) -> np.ndarray:
    """(C, S, S) uint8 crop of `maps` around world `center`, axes aligned with the agent."""
    return occupancy_crops(maps, grid, np.asarray(center, np.float64)[None], pose, cfg)[0]


def occupancy_crops(maps: np.ndarray, grid: MapGrid, centers: np.ndarray, pose: Pose, cfg: FeatureConfig) -> np.ndarray:
    """(n, C, S, S) uint8 crops of `maps` around n world `centers` at once (see `occupancy_crop`)."""
    s, res = cfg.crop_size, cfg.crop_resolution
    offsets = (np.arange(s) + 0.5 - s / 2.0) * res
    forward = offsets[::-1]  # row 0 is the farthest ahead
    f_grid, r_grid = np.meshgrid(forward, offsets, indexing="ij")
    world = (
        np.asarray(centers, np.float64)[:, None, None, :]
        + r_grid[..., None] * right_vector(pose.yaw)
        + f_grid[..., None] * forward_vector(pose.yaw)
    )
    cells = grid.world_to_cell(world)
    inside = grid.in_bounds(cells)
    rows = np.clip(cells[..., 0], 0, grid.rows - 1)
    cols = np.clip(cells[..., 1], 0, grid.cols - 1)
    crop = (maps[:, rows, cols] != 0) & inside[None]  # (C, n, S, S)
    return crop.transpose(1, 0, 2, 3).astype(np.uint8)


def _check_maps(maps: np.ndarray, grid: MapGrid, cfg: FeatureConfig) -> np.ndarray:
    maps = np.asarray(maps)
    if maps.ndim == 2:
        maps = maps[None]
    if maps.ndim != 3 or maps.shape[1:] != grid.shape:
        raise ValueError(
            f"maps must be (rows, cols) or (C, rows, cols) matching the grid {grid.shape}, got {maps.shape}"
        )
    if maps.dtype not in (np.bool_, np.uint8):
        raise ValueError(f"maps must be bool or uint8, got dtype {maps.dtype}")
    if maps.shape[0] != cfg.crop_channels:
        raise ValueError(f"maps has {maps.shape[0]} channel(s), feature config crop_channels says {cfg.crop_channels}")
    return maps


def frontier_features(
    frontiers: list[Frontier], maps: np.ndarray, grid: MapGrid, pose: Pose, cfg: FeatureConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Scalar features, occupancy crops, world waypoints and ids of the frontiers (all at once)."""
    maps = _check_maps(maps, grid, cfg)
    n, s = len(frontiers), cfg.crop_size
    feats = np.zeros((n, FRONTIER_DIM), np.float32)
    ids = np.array([fr.frontier_id for fr in frontiers], np.int64)
    if not n:
        return feats, np.zeros((0, cfg.crop_channels, s, s), np.uint8), np.zeros((0, 3), np.float64), ids
    for fr in frontiers:
        if np.asarray(fr.waypoint).shape != (3,) or np.asarray(fr.centroid).shape != (3,):
            raise ValueError(f"frontier {fr.frontier_id} waypoint and centroid must be (3,) world points")
    waypoints = np.stack([np.asarray(fr.waypoint, np.float64) for fr in frontiers])
    ego = _egocentric(waypoints, pose)
    centroid = _egocentric(np.stack([np.asarray(fr.centroid, np.float64) for fr in frontiers]), pose)
    feats[:, :3] = ego
    feats[:, 3] = np.hypot(ego[:, 0], ego[:, 2])
    feats[:, 4] = [fr.extent for fr in frontiers]
    feats[:, 5] = [fr.unknown_area for fr in frontiers]
    feats[:, 6:9] = centroid
    return feats, occupancy_crops(maps, grid, waypoints, pose, cfg), waypoints, ids


def scene_features(
    frontiers: list[Frontier],
    objects: list[SceneObject],
    maps: np.ndarray,
    grid: MapGrid,
    pose: Pose,
    cfg: FeatureConfig,
    frame: EpisodeFrame | None = None,
) -> SceneFeatures:
    """Everything the scene encoder needs for one decision; `maps` is (C, rows, cols) bool/uint8;
    `frame` is the episode frame (needed by an encoder with an `episode_position`)."""
    pts, pmask, box, centres, oids = object_features(objects, pose, cfg)
    feats, crops, waypoints, fids = frontier_features(frontiers, maps, grid, pose, cfg)
    return SceneFeatures(pts, pmask, box, centres, oids, feats, crops, waypoints, fids, frame)


def episode_xy(features: SceneFeatures) -> tuple[np.ndarray, np.ndarray]:
    """(objects (No, 2), frontiers (Nf, 2)) episode-frame coordinates of the entities, as the LM
    writes them (`EpisodeFrame.to_episode` of the world box centre / waypoint); NaN without a frame."""
    frame = features.episode_frame
    if frame is None:
        return np.full((features.n_objects, 2), np.nan), np.full((features.n_frontiers, 2), np.nan)
    objects = frame.to_episode(features.object_positions.reshape(-1, 3)).reshape(-1, 2)
    frontiers = frame.to_episode(features.frontier_positions.reshape(-1, 3)).reshape(-1, 2)
    return objects, frontiers


def collate(items: list[SceneFeatures]) -> SceneBatch:
    """Pad to the largest entity counts in the batch (at least one slot each, masked off)."""
    if not items:
        raise ValueError("collate needs at least one SceneFeatures")
    b = len(items)
    n_obj = max(1, max(it.n_objects for it in items))
    n_fr = max(1, max(it.n_frontiers for it in items))
    p = items[0].object_points.shape[1]
    c, s = items[0].frontier_crops.shape[1], items[0].frontier_crops.shape[-1]
    out = SceneBatch(
        object_points=torch.zeros(b, n_obj, p, POINT_DIM),
        object_point_mask=torch.zeros(b, n_obj, p, dtype=torch.bool),
        object_box=torch.zeros(b, n_obj, OBJECT_BOX_DIM),
        object_mask=torch.zeros(b, n_obj, dtype=torch.bool),
        frontier_feats=torch.zeros(b, n_fr, FRONTIER_DIM),
        frontier_crops=torch.zeros(b, n_fr, c, s, s),
        frontier_mask=torch.zeros(b, n_fr, dtype=torch.bool),
        object_episode_xy=torch.zeros(b, n_obj, 2),
        frontier_episode_xy=torch.zeros(b, n_fr, 2),
    )
    for i, it in enumerate(items):
        if it.object_points.shape[1] != p or it.frontier_crops.shape[1:] != (c, s, s):
            raise ValueError(f"batch item {i} was made with a different FeatureConfig than item 0")
        no, nf = it.n_objects, it.n_frontiers
        out.object_points[i, :no] = torch.from_numpy(it.object_points)
        out.object_point_mask[i, :no] = torch.from_numpy(it.object_point_mask)
        out.object_box[i, :no] = torch.from_numpy(it.object_box)
        out.object_mask[i, :no] = True
        out.frontier_feats[i, :nf] = torch.from_numpy(it.frontier_feats)
        out.frontier_crops[i, :nf] = torch.from_numpy(it.frontier_crops).float()
        out.frontier_mask[i, :nf] = True
        obj_xy, fr_xy = episode_xy(it)
        out.object_episode_xy[i, :no] = torch.from_numpy(obj_xy).float()
        out.frontier_episode_xy[i, :nf] = torch.from_numpy(fr_xy).float()
    return out
