"""The agent's persistent object bank: pixels of one instance id fused across frames.

The instance id in `Frame.semantic` only says which pixels belong together (0 is background or
structure and is ignored); the bank never reads a category. Each instance with at least
`min_object_pixels` valid pixels in a frame updates one `SceneObject`: its box grows over every
point ever seen, and its points are a bottom-k voxel sample: points are snapped to voxels of
`object_voxel_size`, each voxel gets a fixed pseudo-random priority from a hash of its integer
coordinates, and the `points_per_object` voxels of lowest priority are kept (one point each, the
first seen in it). That is a uniform sample of the occupied voxels whose choice of voxels does
not depend on the order frames arrive in, and a kept point only leaves when a voxel of lower
priority is seen. Points come from every `pixel_stride`-th pixel; pixel counts (for
`min_object_pixels` and `n_pixels`) are taken at full resolution.

Capacity: the bank never holds more than `bank_capacity` objects (MTU3D caps at 400). A new
instance that finds it full evicts the object seen least recently, fewest views first, then
lowest object id; objects seen in the current frame are never evicted (the newcomer is dropped
instead). Evictions are recorded in `evicted` as (step, object_id, instance_key); an evicted
instance seen again starts a new object with a new id.
"""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np

from softnav.mapping.config import MappingConfig
from softnav.mapping.occupancy import camera_rays, validate_camera_to_world, validate_depth, validate_hfov
from softnav.types import Frame, SceneObject

log = logging.getLogger(__name__)

_MASK64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """A fixed 64-bit mixing hash (SplitMix64's finaliser): deterministic voxel priorities."""
    with np.errstate(over="ignore"):
        z = (x + np.uint64(0x9E3779B97F4A7C15)) & _MASK64
        z = ((z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & _MASK64
        z = ((z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & _MASK64
        return z ^ (z >> np.uint64(31))


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N,) uint64 key of each point's voxel: 21 bits per axis, valid within +-20 km at 2 cm."""
    index = np.floor(points / voxel_size).astype(np.int64) + (1 << 20)
    if index.size and (index.min() < 0 or index.max() >= 1 << 21):
        raise ValueError(f"object points lie too far from the origin for voxel size {voxel_size} m")
    index = index.astype(np.uint64)
    return (index[:, 0] << np.uint64(42)) | (index[:, 1] << np.uint64(21)) | index[:, 2]


@dataclasses.dataclass
class _Track:
    """One object's state: the public SceneObject plus its kept voxels' keys and priorities."""

    obj: SceneObject
    keys: np.ndarray  # (P,) uint64 voxel keys of obj.points
    priority: np.ndarray  # (P,) uint64, ascending


class ObjectBank:
    """Persistent objects of one episode, keyed by instance id, capped at `bank_capacity`."""

    def __init__(self, config: MappingConfig) -> None:
        if config.bank_capacity < 1 or config.points_per_object < 1 or config.object_voxel_size <= 0:
            raise ValueError(
                "config needs bank_capacity >= 1, points_per_object >= 1 and object_voxel_size > 0, got"
                f" {config.bank_capacity}, {config.points_per_object}, {config.object_voxel_size}"
            )
        self.config = config
        self._tracks: dict[int, _Track] = {}  # instance_key -> track
        self._next_id = 0
        self.evicted: list[tuple[int, int, int]] = []  # (step, object_id, instance_key)
        self.dropped = 0  # new instances turned away because every object was seen this frame

    def __len__(self) -> int:
        return len(self._tracks)

    def objects(self) -> list[SceneObject]:
        """Copies of every object, by ascending object id."""
        tracks = sorted(self._tracks.values(), key=lambda t: t.obj.object_id)
        return [_copy(t.obj) for t in tracks]

    def get(self, instance_key: int) -> SceneObject | None:
        """A copy of the object fused from `instance_key`, if the bank holds it."""
        track = self._tracks.get(int(instance_key))
        return None if track is None else _copy(track.obj)

    def update(self, frame: Frame, step: int, floor_y: float) -> None:
        """Fuse one frame's instances. Points below `floor_y - floor_clearance` are dropped as bad depth."""
        if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
            raise ValueError(f"step must be a non-negative integer, got {step!r}")
        if not math.isfinite(floor_y):
            raise ValueError(f"floor_y must be a finite height in metres, got {floor_y!r}")
        depth = validate_depth(frame.depth)
        pose = validate_camera_to_world(frame.camera_to_world)
        hfov = validate_hfov(frame.hfov)
        semantic, rgb = _validate_semantic_rgb(frame, depth.shape)
        cfg = self.config

        # Pixel counts at full resolution decide which instances count; points come from every
        # `pixel_stride`-th pixel (an instance too thin for that grid falls back to all its pixels).
        valid = (semantic > 0) & (depth > 0.0) & (depth < cfg.max_depth)
        keys, counts = _instance_counts(semantic[valid])
        eligible = keys[counts >= cfg.min_object_pixels]
        if len(eligible) == 0:
            return
        stride = cfg.pixel_stride
        sub = (slice(stride // 2, None, stride), slice(stride // 2, None, stride))
        sub_ids = np.where(valid[sub], semantic[sub], 0).reshape(-1)
        sub_pixels = np.flatnonzero(_member(sub_ids, eligible))
        sub_pixels = sub_pixels[np.argsort(sub_ids[sub_pixels], kind="stable")]
        bounds = np.searchsorted(sub_ids[sub_pixels], eligible, side="left")
        ends = np.searchsorted(sub_ids[sub_pixels], eligible, side="right")
        sub_rays, sub_depth = camera_rays(depth.shape[1], depth.shape[0], hfov, stride), depth[sub].reshape(-1)
        sub_rgb = rgb[sub].reshape(-1, 3)
        seen: list[tuple[int, int, np.ndarray, np.ndarray]] = []
        for key, lo, hi in zip(eligible.tolist(), bounds.tolist(), ends.tolist(), strict=True):
            if hi > lo:
                idx = sub_pixels[lo:hi]
                rays, d, colors = sub_rays[:, idx], sub_depth[idx], sub_rgb[idx]
            else:
                idx = np.flatnonzero((semantic == key) & valid)
                rays = camera_rays(depth.shape[1], depth.shape[0], hfov, 1)[:, idx]
                d, colors = depth.reshape(-1)[idx], rgb.reshape(-1, 3)[idx]
            points = (pose[:3, :3] @ (rays * d)).T + pose[:3, 3]
            keep = points[:, 1] >= floor_y - cfg.floor_clearance
            if not keep.any():
                continue
            n_pixels = int(counts[np.searchsorted(keys, key)])
            seen.append((key, n_pixels, points[keep], colors[keep]))

        # Known instances first, then newcomers, largest first, so a full bank keeps the biggest.
        seen.sort(key=lambda s: (s[0] not in self._tracks, -s[1], s[0]))
        for key, n_pixels, points, colors in seen:
            track = self._tracks.get(key)
            if track is None:
                if len(self._tracks) >= cfg.bank_capacity and not self._evict_one(step):
                    self.dropped += 1
                    continue
                track = self._new_track(key, step)
            self._fuse(track, points.astype(np.float32), colors, n_pixels, step)

    def _new_track(self, key: int, step: int) -> _Track:
        obj = SceneObject(
            object_id=self._next_id,
            instance_key=key,
            points=np.zeros((0, 3), np.float32),
            colors=np.zeros((0, 3), np.uint8),
            bbox_min=np.full(3, np.inf),
            bbox_max=np.full(3, -np.inf),
            first_seen=step,
            last_seen=step,
        )
        self._next_id += 1
        track = _Track(obj, np.zeros(0, np.uint64), np.zeros(0, np.uint64))
        self._tracks[key] = track
        return track

    def _evict_one(self, step: int) -> bool:
        """Drop the least recently seen object (fewest views, then lowest id); False if all are current."""
        victim = min(self._tracks.values(), key=lambda t: (t.obj.last_seen, t.obj.n_views, t.obj.object_id))
        if victim.obj.last_seen >= step:
            return False
        del self._tracks[victim.obj.instance_key]
        self.evicted.append((step, victim.obj.object_id, victim.obj.instance_key))
        log.debug("object bank full: evicted object %d (instance %d)", victim.obj.object_id, victim.obj.instance_key)
        return True

    def _fuse(self, track: _Track, points: np.ndarray, colors: np.ndarray, n_pixels: int, step: int) -> None:
        obj, cap = track.obj, self.config.points_per_object
        obj.bbox_min = np.minimum(obj.bbox_min, points.min(axis=0))
        obj.bbox_max = np.maximum(obj.bbox_max, points.max(axis=0))
        obj.n_views += 1
        obj.n_pixels += n_pixels
        obj.last_seen = max(obj.last_seen, step)
        keys = voxel_keys(points.astype(np.float64), self.config.object_voxel_size)
        priority = _splitmix64(keys)
        if len(track.priority) >= cap:  # only voxels that would enter the bottom-k matter
            enter = priority < track.priority[-1]
            keys, priority, points, colors = keys[enter], priority[enter], points[enter], colors[enter]
        if len(keys) == 0:
            return
        # Existing points first, so a voxel already kept keeps its point (np.unique takes the first).
        all_keys = np.concatenate([track.keys, keys])
        _, first = np.unique(all_keys, return_index=True)
        all_priority = np.concatenate([track.priority, priority])[first]
        chosen = first[np.argsort(all_priority, kind="stable")[:cap]]
        track.keys = all_keys[chosen]
        track.priority = np.concatenate([track.priority, priority])[chosen]
        obj.points = np.concatenate([obj.points, points])[chosen]
        obj.colors = np.concatenate([obj.colors, colors])[chosen]


def _instance_counts(ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sorted distinct ids and their pixel counts (bincount when ids are small, else a sort)."""
    if len(ids) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    if int(ids.max()) < 1 << 22:
        counts = np.bincount(ids)
        keys = np.flatnonzero(counts)
        return keys, counts[keys]
    keys, counts = np.unique(ids, return_counts=True)
    return keys.astype(np.int64), counts


def _member(ids: np.ndarray, sorted_keys: np.ndarray) -> np.ndarray:
    """np.isin(ids, sorted_keys) for non-negative ids: a table lookup when ids are small."""
    if len(sorted_keys) == 0 or len(ids) == 0:
        return np.zeros(ids.shape, bool)
    top = int(ids.max())
    if top >= 1 << 22:
        return np.isin(ids, sorted_keys)
    table = np.zeros(max(top, int(sorted_keys[-1])) + 1, bool)
    table[sorted_keys] = True
    return table[ids]


def _validate_semantic_rgb(frame: Frame, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    semantic = frame.semantic
    if semantic is None:
        raise ValueError("frame.semantic is None; the object bank needs instance ids for every pixel")
    if not isinstance(semantic, np.ndarray) or not np.issubdtype(semantic.dtype, np.integer):
        raise ValueError(f"frame.semantic must be an integer numpy array of instance ids, got {type(semantic)}")
    if semantic.ndim == 3 and semantic.shape[2] == 1:
        semantic = semantic[..., 0]
    if semantic.shape != shape:
        raise ValueError(f"frame.semantic has shape {semantic.shape}; expected the depth's {shape}")
    if semantic.size and semantic.min() < 0:
        raise ValueError("frame.semantic holds negative instance ids; expected ids >= 0 (0 = background)")
    rgb = frame.rgb
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.shape != (*shape, 3):
        got = rgb.shape if isinstance(rgb, np.ndarray) else type(rgb).__name__
        raise ValueError(f"frame.rgb must be a uint8 array of shape {(*shape, 3)}, got {got}")
    return semantic, rgb


def _copy(obj: SceneObject) -> SceneObject:
    return dataclasses.replace(
        obj,
        points=obj.points.copy(),
        colors=obj.colors.copy(),
        bbox_min=obj.bbox_min.copy(),
        bbox_max=obj.bbox_max.copy(),
    )
