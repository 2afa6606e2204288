"""Object instances from depth + RGB + pose alone: what a robot's camera gives, no simulator ids.

`GeometricSegmenter` is classical and weight-free. Per frame, at every `stride`-th pixel:

1. back-project depth to world points; surface normals from the neighbours' points;
2. drop structure by height and normal: floor (within `floor_band` of the floor), ceiling
   (downward normals above `ceiling_min_height`);
3. grow regions over 4-neighbours that are depth-continuous (relative jump below `depth_jump`)
   and of the same chromaticity (shading-invariant r, g share; differ by less than `chroma_jump`),
   as connected components of that neighbour graph;
4. drop regions of fewer than `min_region_pixels` and walls: regions whose normals are horizontal
   (`wall_max_normal_y`), that are planar, and that span at least `wall_min_width` along the floor.

Across frames, a region becomes a persistent instance key by 3D fusion: each instance owns the
coarse voxels (`fusion_voxel`) its points fell in; a region whose voxels are at least
`fusion_overlap` owned by one instance takes that instance's key, otherwise it opens a new one.
The object bank then fuses the keyed pixels exactly as it fuses simulator ids. Categories are
never read: recognising what an instance is stays the scene encoder's job.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from softnav.mapping.config import PerceptionConfig
from softnav.mapping.object_bank import voxel_keys
from softnav.mapping.occupancy import camera_rays, validate_camera_to_world, validate_depth, validate_hfov
from softnav.types import Frame

SEGMENTERS = ("ground-truth", "geometric")


class GeometricSegmenter:
    """Per-frame region growing plus cross-frame 3D fusion into persistent instance keys."""

    def __init__(self, cfg: PerceptionConfig) -> None:
        check_perception(cfg)
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        """A new episode: no instances."""
        self._owner: dict[int, int] = {}  # coarse voxel key -> instance key
        self._next_key = 1

    def segment(self, frame: Frame, floor_y: float) -> np.ndarray:
        """(H, W) int32 persistent instance keys for `frame` (0: structure, background or invalid)."""
        labels, points = self.regions(frame, floor_y)
        out = np.zeros(labels.shape, np.int32)
        n = int(labels.max()) if labels.size else 0
        if n == 0:
            return self._upsample(out, frame)
        remap = np.zeros(n + 1, np.int32)
        flat_labels = labels.reshape(-1)
        flat_points = points.reshape(-1, 3)
        order = np.argsort(flat_labels, kind="stable")
        sorted_labels = flat_labels[order]
        starts = np.searchsorted(sorted_labels, np.arange(1, n + 1), side="left")
        ends = np.searchsorted(sorted_labels, np.arange(1, n + 1), side="right")
        # Largest regions claim voxels first, so a small region cannot steal a large one's key.
        sizes = ends - starts
        for region in np.argsort(-sizes, kind="stable"):
            pixels = order[starts[region] : ends[region]]
            remap[region + 1] = self._fuse(flat_points[pixels])
        out = remap[labels]
        return self._upsample(out, frame)

    def regions(self, frame: Frame, floor_y: float) -> tuple[np.ndarray, np.ndarray]:
        """Per-frame regions at the segmenter's stride: (h, w) labels 1..K (0 none) and (h, w, 3) world points."""
        cfg = self.cfg
        depth = validate_depth(frame.depth)
        pose = validate_camera_to_world(frame.camera_to_world)
        hfov = validate_hfov(frame.hfov)
        rgb = np.asarray(frame.rgb)
        if rgb.dtype != np.uint8 or rgb.shape != (*depth.shape, 3):
            raise ValueError(f"frame.rgb must be a uint8 array of shape {(*depth.shape, 3)}, got {rgb.shape}")
        s = cfg.stride
        h_full, w_full = depth.shape
        d = depth[s // 2 :: s, s // 2 :: s].astype(np.float64)
        h, w = d.shape
        rays = camera_rays(w_full, h_full, hfov, s).astype(np.float64)  # (3, h*w)
        cam = (rays * d.reshape(-1)).T
        world = (cam @ pose[:3, :3].T + pose[:3, 3]).reshape(h, w, 3)
        valid = (d > cfg.min_depth) & (d < cfg.max_range)

        normals = _normals(world, valid)
        height = world[..., 1] - floor_y
        floor = height < cfg.floor_band
        ceiling = (height > cfg.ceiling_min_height) & (np.abs(normals[..., 1]) > 0.9)
        keep = valid & ~floor & ~ceiling

        colour = rgb[s // 2 :: s, s // 2 :: s].astype(np.float64)
        chroma = colour[..., :2] / np.maximum(colour[..., 0] + colour[..., 1] + colour[..., 2], 1.0)[..., None]
        cos_normal = np.cos(np.radians(cfg.plane_normal_deg))
        pairs = []  # per direction (right, down): (a, b, surface joined, plane joined)
        for a, b in _NEIGHBOURS:
            near = np.minimum(d[a], d[b])
            surface = keep[a] & keep[b] & (np.abs(d[a] - d[b]) < cfg.depth_jump * near)
            surface &= _max_abs_diff(chroma[a], chroma[b]) < cfg.chroma_jump
            na, nb = normals[a], normals[b]
            turn = na[..., 0] * nb[..., 0] + na[..., 1] * nb[..., 1] + na[..., 2] * nb[..., 2]
            plane = surface & (turn > cos_normal)  # False where a normal is undefined (NaN)
            pairs.append((a, b, surface, plane))

        # Walls: planes (surfaces split where the normal turns) that are vertical and wide, tall or
        # fill much of the view; they are removed before objects are grown.
        planes = _components(keep, pairs[0][3], pairs[1][3])
        sizes = np.bincount(planes.reshape(-1))
        structure = ~keep | self._walls(planes, sizes, world, normals)[planes]
        # Pixels on no plane (their normals straddle an edge) next to a wall, floor or ceiling
        # belong to it: otherwise they grow into thin strips along every silhouette.
        planeless = keep & (sizes[planes] < cfg.min_region_pixels)
        below_structure = floor | ceiling
        for _ in range(cfg.seam_pixels):
            grown = structure.copy()
            for a, b, surface, _ in pairs:
                grown[a] |= surface & structure[b] & planeless[a]
                grown[b] |= surface & structure[a] & planeless[b]
            grown[1:] |= ~keep[:-1] & planeless[1:] & below_structure[:-1]
            grown[:-1] |= ~keep[1:] & planeless[:-1] & below_structure[1:]
            structure = grown
        free = ~structure
        objects = _components(free, pairs[0][2], pairs[1][2])
        objects = _merge_adjacent(objects, world, chroma, cfg.merge_gap, cfg.chroma_jump)
        # a region with no interior (pixels whose 4 neighbours are all of it) is a seam along a
        # silhouette, not an object
        interior = np.zeros((h, w), bool)
        centre = objects[1:-1, 1:-1]
        interior[1:-1, 1:-1] = (
            (centre > 0)
            & (centre == objects[:-2, 1:-1])
            & (centre == objects[2:, 1:-1])
            & (centre == objects[1:-1, :-2])
            & (centre == objects[1:-1, 2:])
        )
        n = int(objects.max()) + 1
        flat = objects.reshape(-1)
        inner = np.bincount(objects[interior], minlength=n)
        counts = np.bincount(flat, minlength=n)
        chosen = (counts >= cfg.min_region_pixels) & (inner >= cfg.min_region_pixels // 2)
        chosen[0] = False
        # labels 1..K in order of each region's first pixel (row-major)
        first = np.full(n, flat.size, np.int64)
        np.minimum.at(first, flat, np.arange(flat.size))
        ids = np.flatnonzero(chosen)
        relabel = np.zeros(n, np.int32)
        relabel[ids[np.argsort(first[ids], kind="stable")]] = np.arange(1, len(ids) + 1, dtype=np.int32)
        return relabel[objects], world

    def _walls(self, planes: np.ndarray, sizes: np.ndarray, world: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """(K,) bool: which planes are structure. A plane of at least `min_region_pixels` is a wall
        when its normals are horizontal and it is wide along the floor, or tall, or fills much of
        the view; all planes at once (the median test by counting, percentiles from one sort)."""
        cfg = self.cfg
        n = len(sizes)
        candidate = sizes >= cfg.min_region_pixels
        candidate[0] = False
        flat = planes.reshape(-1)
        mask = candidate[flat]
        wall = np.zeros(n, bool)
        if not mask.any():
            return wall
        index = np.flatnonzero(mask)
        label = flat[index]
        count = np.bincount(label, minlength=n)
        nx, ny, nz = (normals[..., k].reshape(-1)[index] for k in range(3))
        good = np.isfinite(nx) & np.isfinite(ny) & np.isfinite(nz)
        vertical = _median_at_most(label[good], np.abs(ny[good]), n, cfg.wall_max_normal_y)
        vertical &= np.bincount(label[good], minlength=n) >= 3

        share = count / planes.size
        wall = vertical & (share >= cfg.wall_min_share)
        # the extent tests, for the vertical planes that do not fill the view
        measure = vertical & ~wall
        if measure.any():
            keep = measure[label]
            label, points = label[keep], world.reshape(-1, 3)[index[keep]]
            safe = np.maximum(count, 1)
            x = points[:, 0] - (np.bincount(label, weights=points[:, 0], minlength=n) / safe)[label]
            z = points[:, 2] - (np.bincount(label, weights=points[:, 2], minlength=n) / safe)[label]
            scatter = np.empty((n, 2, 2))
            scatter[:, 0, 0] = np.bincount(label, weights=x * x, minlength=n)
            scatter[:, 0, 1] = scatter[:, 1, 0] = np.bincount(label, weights=x * z, minlength=n)
            scatter[:, 1, 1] = np.bincount(label, weights=z * z, minlength=n)
            _, vectors = np.linalg.eigh(scatter)
            principal = vectors[:, :, 1]  # the largest eigenvalue's: the plane's direction along the floor
            along = x * principal[label, 0] + z * principal[label, 1]
            lo, hi = _grouped_percentiles(label, along, n, (2, 98))
            width = hi - lo
            lo, hi = _grouped_percentiles(label, points[:, 1], n, (2, 98))
            span = hi - lo
            wall |= measure & ((width >= cfg.wall_min_width) | (span >= cfg.wall_min_height))
        return wall

    def _fuse(self, points: np.ndarray) -> int:
        """The persistent key of a region's world points (an old instance it overlaps, or a new one)."""
        cfg = self.cfg
        voxels = np.unique(voxel_keys(points, cfg.fusion_voxel)).tolist()
        owners: dict[int, int] = {}
        for v in voxels:
            owner = self._owner.get(v)
            if owner is not None:
                owners[owner] = owners.get(owner, 0) + 1
        key = 0
        if owners:
            best, count = max(owners.items(), key=lambda kv: (kv[1], -kv[0]))
            if count >= cfg.fusion_overlap * len(voxels):
                key = best
        if key == 0:
            key = self._next_key
            self._next_key += 1
        for v in voxels:
            self._owner.setdefault(v, key)
        return key

    def _upsample(self, labels: np.ndarray, frame: Frame) -> np.ndarray:
        """Stride labels back to full resolution (nearest), zero where the full-resolution depth is invalid."""
        s = self.cfg.stride
        depth = validate_depth(frame.depth)
        full = np.repeat(np.repeat(labels, s, axis=0), s, axis=1)
        h, w = depth.shape
        out = np.zeros((h, w), np.int32)
        out[: min(h, full.shape[0]), : min(w, full.shape[1])] = full[:h, :w]
        out[~((depth > self.cfg.min_depth) & (depth < self.cfg.max_range))] = 0
        return out


_NEIGHBOURS = (
    ((slice(None), slice(0, -1)), (slice(None), slice(1, None))),  # each pixel and the one to its right
    ((slice(0, -1), slice(None)), (slice(1, None), slice(None))),  # ... and the one below it
)


def _max_abs_diff(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """max over the last axis (of length 2) of |x - y|, without a slow reduction over a short axis."""
    diff = np.abs(x - y)
    return np.maximum(diff[..., 0], diff[..., 1])


def _components(keep: np.ndarray, join_right: np.ndarray, join_down: np.ndarray) -> np.ndarray:
    """(h, w) component ids (>= 1) of the pixels in `keep` over the joined 4-neighbour pairs; 0 outside.

    Labelled by `scipy.ndimage.label` on a grid of twice the resolution whose even cells are the
    pixels and whose cells between two pixels are their join, so that its 4-connectivity follows
    exactly the joined pairs. Ids are in order of each component's first pixel.
    """
    h, w = keep.shape
    grid = np.zeros((2 * h - 1, 2 * w - 1), bool)
    grid[::2, ::2] = keep
    grid[::2, 1::2] = join_right & keep[:, :-1] & keep[:, 1:]
    grid[1::2, ::2] = join_down & keep[:-1] & keep[1:]
    labels, _ = ndimage.label(grid)
    return labels[::2, ::2]


def _grouped_sorted(label: np.ndarray, values: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`values` sorted within each group, each group's start in that order, and its size."""
    by_value = np.argsort(values)
    small = np.uint16 if n <= np.iinfo(np.uint16).max else np.int64  # a radix sort for small ids
    order = by_value[np.argsort(label[by_value].astype(small), kind="stable")]
    count = np.bincount(label, minlength=n)
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    return values[order], start, count


def _grouped_percentiles(label: np.ndarray, values: np.ndarray, n: int, qs: tuple[float, ...]) -> list[np.ndarray]:
    """(n,) the q-th percentile of each group's values for each q, as `np.percentile` (linear)
    computes it; NaN for an empty group. One sort for all of them."""
    ordered, start, count = _grouped_sorted(label, values, n)
    some = count > 0
    out = []
    for q in qs:
        virtual = (q / 100) * (count[some] - 1)
        below = np.floor(virtual)
        gamma = virtual - below
        lo = start[some] + below.astype(np.int64)
        hi = start[some] + np.minimum(below.astype(np.int64) + 1, count[some] - 1)
        a, b = ordered[lo], ordered[hi]
        diff = b - a
        value = np.full(n, np.nan)
        value[some] = np.where(gamma >= 0.5, b - diff * (1 - gamma), a + diff * gamma)  # numpy's _lerp
        out.append(value)
    return out


def _median_at_most(label: np.ndarray, values: np.ndarray, n: int, limit: float) -> np.ndarray:
    """(n,) bool: whether each group's median (as `np.median`: the mean of the middle two for an
    even size) is at most `limit`, by counting rather than sorting; False for an empty group."""
    size = np.bincount(label, minlength=n)
    below = values <= limit
    at_most = np.bincount(label[below], minlength=n)
    out = 2 * at_most > size  # odd: the middle value is at most; even: both middle values are
    tie = (size % 2 == 0) & (2 * at_most == size) & (size > 0)  # the middle two straddle the limit
    if tie.any():
        lower = np.full(n, -np.inf)  # the largest value at most the limit, and the smallest above
        upper = np.full(n, np.inf)
        np.maximum.at(lower, label[below], values[below])
        np.minimum.at(upper, label[~below], values[~below])
        out[tie] = (lower[tie] + upper[tie]) / 2 <= limit
    return out


def _merge_adjacent(
    components: np.ndarray, world: np.ndarray, chroma: np.ndarray, gap: float, chroma_jump: float
) -> np.ndarray:
    """Join touching components of one colour whose touching pixels are within `gap` metres.

    Region growing splits an object where its depth jumps inside it (a shelf's boards, a
    recessed door); parts of one object share its colour and touch in 3D.
    """
    n = int(components.max()) + 1
    if n <= 2:
        return components
    flat = components.reshape(-1)
    counts = np.bincount(flat, minlength=n).astype(np.float64)
    mean = np.stack([np.bincount(flat, weights=chroma[..., k].reshape(-1), minlength=n) for k in range(2)], axis=1)
    mean /= np.maximum(counts, 1.0)[:, None]
    r, c = [], []
    for a, b in _NEIGHBOURS:
        la, lb = components[a], components[b]
        touch = np.nonzero((la > 0) & (lb > 0) & (la != lb))  # few pixels: measure only these
        step = world[a][touch] - world[b][touch]
        near = np.sqrt(step[:, 0] ** 2 + step[:, 1] ** 2 + step[:, 2] ** 2) < gap
        r.append(la[touch][near])
        c.append(lb[touch][near])
    ra, ca = np.concatenate(r), np.concatenate(c)
    same = _max_abs_diff(mean[ra], mean[ca]) < chroma_jump
    graph = coo_matrix((np.ones(int(same.sum()), np.int8), (ra[same], ca[same])), shape=(n, n))
    _, merged = connected_components(graph, directed=False)
    merged = merged + 1
    merged[0] = 0
    return merged[components]


def _normals(world: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(h, w, 3) unit normals from the image-space gradients of world points; NaN where undefined.

    Their sign is arbitrary: only |n_y| and the angle between neighbours' normals are used.
    """
    x, y, z = (_gradients(world[..., k]) for k in range(3))  # each (d/dcolumn, d/drow)
    # the cross product of the column and row gradients, as np.cross computes it
    n = np.stack([y[0] * z[1] - z[0] * y[1], z[0] * x[1] - x[0] * z[1], x[0] * y[1] - y[0] * x[1]], -1)
    norm = np.sqrt(n[..., 0] ** 2 + n[..., 1] ** 2 + n[..., 2] ** 2)[..., None]
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / norm
    n[~valid] = np.nan
    return n


def _gradients(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """np.gradient of a 2D array along columns and rows (central inside, one-sided at the edges)."""
    out = []
    for axis in (1, 0):
        g = np.empty_like(f)
        inner, lo, hi = [slice(None)] * 2, [slice(None)] * 2, [slice(None)] * 2
        inner[axis], lo[axis], hi[axis] = slice(1, -1), slice(None, -2), slice(2, None)
        g[tuple(inner)] = (f[tuple(hi)] - f[tuple(lo)]) / 2.0
        first, second, last, before = [slice(None)] * 2, [slice(None)] * 2, [slice(None)] * 2, [slice(None)] * 2
        first[axis], second[axis], last[axis], before[axis] = 0, 1, -1, -2
        g[tuple(first)] = f[tuple(second)] - f[tuple(first)]
        g[tuple(last)] = f[tuple(last)] - f[tuple(before)]
        out.append(g)
    return out[0], out[1]


def check_perception(cfg: PerceptionConfig) -> None:
    """A ValueError naming the first setting out of range."""
    if cfg.segmenter not in SEGMENTERS:
        raise ValueError(f"perception.segmenter {cfg.segmenter!r}: expected one of {', '.join(SEGMENTERS)}")
    if not isinstance(cfg.stride, int) or cfg.stride < 1:
        raise ValueError(f"perception.stride {cfg.stride!r}: expected an integer >= 1")
    positive = (
        "max_range",
        "depth_jump",
        "chroma_jump",
        "fusion_voxel",
        "wall_min_width",
        "wall_min_height",
        "wall_min_share",
    )
    for name in positive:
        value = getattr(cfg, name)
        if not isinstance(value, (int, float)) or not 0 < value < float("inf"):
            raise ValueError(f"perception.{name} {value!r}: expected a number > 0")
    if not 0 < cfg.fusion_overlap <= 1:
        raise ValueError(f"perception.fusion_overlap {cfg.fusion_overlap!r}: expected a share in (0, 1]")


def label_overlap(predicted: np.ndarray, truth: np.ndarray, min_pixels: int) -> dict[str, float]:
    """How well `predicted` regions recover the `truth` instances of one frame.

    For each true instance of at least `min_pixels`, the predicted region that covers most of it
    and their IoU; an instance counts as recovered at IoU >= 0.5. Returns recall, mean IoU,
    the number of true instances and of predicted regions, and the share of predicted pixels
    that lie on structure (truth 0).
    """
    true_ids, true_counts = np.unique(truth[truth > 0], return_counts=True)
    true_ids = true_ids[true_counts >= min_pixels]
    pred_ids = np.unique(predicted[predicted > 0])
    ious = []
    for tid in true_ids:
        t = truth == tid
        under = predicted[t]
        under = under[under > 0]
        if len(under) == 0:
            ious.append(0.0)
            continue
        best = int(np.bincount(under).argmax())
        p = predicted == best
        ious.append(float((t & p).sum() / (t | p).sum()))
    on_structure = float(((predicted > 0) & (truth == 0)).sum() / max(1, (predicted > 0).sum()))
    ious_a = np.asarray(ious)
    return {
        "instances": float(len(true_ids)),
        "regions": float(len(pred_ids)),
        "recall": float((ious_a >= 0.5).mean()) if len(ious_a) else float("nan"),
        "mean_iou": float(ious_a.mean()) if len(ious_a) else float("nan"),
        "on_structure": on_structure,
    }
