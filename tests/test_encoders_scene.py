"""Scene encoder: ordering, equivariance, determinism, persistence, and the feature functions."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from test_encoders_synthetic import SMALL_FEATURES, make_frontier, make_object

from softnav.encoders.config import SceneEncoderConfig
from softnav.encoders.features import collate, occupancy_crop, scene_features
from softnav.encoders.scene import SceneEncoder
from softnav.encoders.text import TextEncoder
from softnav.geometry import MapGrid, forward_vector, right_vector
from softnav.types import FRONTIER, OBJECT, Frontier, Pose

CFG = SceneEncoderConfig(
    embed_dim=64, num_layers=2, num_heads=4, point_hidden=32, crop_hidden=8, features=SMALL_FEATURES
)
POSE = Pose((0.5, 0.0, -1.0), 0.7)


@pytest.fixture(scope="module")
def text() -> TextEncoder:
    return TextEncoder()


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    objects = [make_object(rng, i, i % 6, POSE) for i in range(7)]
    frontiers = [make_frontier(rng, 10 + i, POSE, float(i + 1)) for i in range(4)]
    grid = MapGrid.centered(np.asarray(POSE.position), 0.1, 120)
    maps = np.stack([rng.random(grid.shape) < 0.3, rng.random(grid.shape) < 0.5])
    return frontiers, objects, maps, grid


def test_shapes_and_ordering(text: TextEncoder, scene) -> None:
    frontiers, objects, maps, grid = scene
    tokens = SceneEncoder(CFG, text).encode(frontiers, objects, maps, grid, POSE, "find the bed")
    assert tokens.embeddings.shape == (11, 64)
    assert list(tokens.kinds) == [FRONTIER] * 4 + [OBJECT] * 7
    assert list(tokens.entity_ids) == [10, 11, 12, 13, 0, 1, 2, 3, 4, 5, 6]
    assert np.allclose(tokens.positions[:4], [f.waypoint for f in frontiers])
    assert np.allclose(tokens.positions[4:], [o.center for o in objects])
    assert math.isclose(float(tokens.scores[:4].sum()), 1.0, rel_tol=1e-5)
    assert np.all((tokens.scores >= 0) & (tokens.scores <= 1))


def test_permutation_equivariance(text: TextEncoder, scene) -> None:
    frontiers, objects, maps, grid = scene
    model = SceneEncoder(CFG, text)
    base = model.encode(frontiers, objects, maps, grid, POSE, "find the bed")
    perm_o, perm_f = [3, 0, 6, 1, 5, 2, 4], [2, 0, 3, 1]
    moved = model.encode([frontiers[i] for i in perm_f], [objects[i] for i in perm_o], maps, grid, POSE, "find the bed")
    emb, emb2 = base.embeddings, moved.embeddings
    assert torch.allclose(emb2[:4], emb[:4][perm_f], atol=1e-5)
    assert torch.allclose(emb2[4:], emb[4:][perm_o], atol=1e-5)
    assert np.allclose(moved.scores[4:], base.scores[4:][perm_o], atol=1e-5)


def test_instruction_matters(text: TextEncoder, scene) -> None:
    frontiers, objects, maps, grid = scene
    model = SceneEncoder(CFG, text)
    a = model.encode(frontiers, objects, maps, grid, POSE, "find the bed").embeddings
    b = model.encode(frontiers, objects, maps, grid, POSE, "find the toilet").embeddings
    assert not torch.allclose(a, b, atol=1e-4)


def test_determinism_under_seed(text: TextEncoder, scene) -> None:
    frontiers, objects, maps, grid = scene
    a = SceneEncoder(CFG, text).encode(frontiers, objects, maps, grid, POSE, "find the bed").embeddings
    b = SceneEncoder(CFG, text).encode(frontiers, objects, maps, grid, POSE, "find the bed").embeddings
    other = SceneEncoderConfig(**{**CFG.__dict__, "seed": 1})
    c = SceneEncoder(other, text).encode(frontiers, objects, maps, grid, POSE, "find the bed").embeddings
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)


def test_save_load_round_trip(text: TextEncoder, scene, tmp_path) -> None:
    frontiers, objects, maps, grid = scene
    model = SceneEncoder(CFG, text)
    with torch.no_grad():  # move away from the seeded init so the test sees the saved weights
        for p in model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    model.save_pretrained(tmp_path)
    loaded = SceneEncoder.from_pretrained(tmp_path, text)
    assert loaded.cfg == model.cfg
    a = model.eval().encode(frontiers, objects, maps, grid, POSE, "find the bed")
    b = loaded.encode(frontiers, objects, maps, grid, POSE, "find the bed")
    assert torch.equal(a.embeddings, b.embeddings)
    assert np.array_equal(a.scores, b.scores)


def test_empty_entity_lists(text: TextEncoder, scene) -> None:
    _, objects, maps, grid = scene
    model = SceneEncoder(CFG, text)
    none = model.encode([], [], maps, grid, POSE, "find the bed")
    assert none.embeddings.shape == (0, 64) and none.n_frontiers == 0
    only_objects = model.encode([], objects, maps, grid, POSE, "find the bed")
    assert only_objects.n_objects == 7 and torch.isfinite(only_objects.embeddings).all()


def test_padding_does_not_change_outputs(text: TextEncoder, scene) -> None:
    frontiers, objects, maps, grid = scene
    model = SceneEncoder(CFG, text).eval()
    small = scene_features(frontiers[:2], objects[:3], maps, grid, POSE, SMALL_FEATURES)
    big = scene_features(frontiers, objects, maps, grid, POSE, SMALL_FEATURES)
    with torch.no_grad():
        alone = model(collate([small]), model.text_features(["find the bed"]))
        batched = model(collate([small, big]), model.text_features(["find the bed", "find the bed"]))
    assert torch.allclose(alone.queries[0, :2], batched.queries[0, :2], atol=1e-5)
    assert torch.allclose(alone.queries[0, 2:5], batched.queries[0, 4:7], atol=1e-5)
    assert torch.allclose(alone.decision_logits, batched.decision_logits[:1], atol=1e-5)


def test_features_are_egocentric(scene) -> None:
    frontiers, objects, maps, grid = scene
    a = scene_features(frontiers, objects, maps, grid, POSE, SMALL_FEATURES)
    # Move and turn the whole world with the agent: egocentric features must not change.
    turn, shift = 1.1, np.array([2.0, 0.0, -3.0])
    c, s = math.cos(turn), math.sin(turn)
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # yaw rotation about +y (positive = left)
    origin = np.asarray(POSE.position)

    def move(p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, np.float64) - origin) @ rot.T + origin + shift

    moved_pose = Pose(tuple(origin + shift), POSE.yaw + turn)
    moved_frontiers = [
        Frontier(f.frontier_id, move(f.waypoint), move(f.centroid), f.extent, f.unknown_area) for f in frontiers
    ]
    b = scene_features(moved_frontiers, [], maps, grid, moved_pose, SMALL_FEATURES)
    assert np.allclose(a.frontier_feats, b.frontier_feats, atol=1e-5)


def test_crop_orientation() -> None:
    grid = MapGrid(0.0, 0.0, 0.1, 100, 100)
    occupied = np.zeros((2, 100, 100), np.uint8)
    centre = np.array([5.0, 0.0, 5.0])
    pose = Pose((5.0, 0.0, 8.0), 0.0)  # facing -z
    ahead = centre + np.array([0.0, 0.0, -0.5])  # 0.5 m ahead of the waypoint
    cell = grid.world_to_cell(ahead)
    occupied[0, cell[0], cell[1]] = 1
    crop = occupancy_crop(occupied, grid, centre, pose, SMALL_FEATURES)
    rows, cols = np.nonzero(crop[0])
    assert rows.size == 1 and rows[0] < 8 and 7 <= cols[0] <= 8  # upper half, centre column


def test_feature_errors(scene) -> None:
    frontiers, objects, maps, grid = scene
    with pytest.raises(ValueError, match="channel"):
        scene_features(frontiers, objects, maps[:1], grid, POSE, SMALL_FEATURES)
    with pytest.raises(ValueError, match="dtype"):
        scene_features(frontiers, objects, maps.astype(np.float32), grid, POSE, SMALL_FEATURES)
    with pytest.raises(ValueError, match="matching the grid"):
        scene_features(frontiers, objects, maps[:, :10], grid, POSE, SMALL_FEATURES)
    bad = make_object(np.random.default_rng(1), 99, 0, POSE)
    bad.colors = bad.colors[:3]
    with pytest.raises(ValueError, match="object 99"):
        scene_features(frontiers, [bad], maps, grid, POSE, SMALL_FEATURES)
    with pytest.raises(FileNotFoundError, match="lacks"):
        SceneEncoder.from_pretrained("/nonexistent/encoder")


def _per_entity_reference(frontiers, objects, maps, grid, pose, cfg):
    """The features computed entity by entity, as before they were vectorised (the reference)."""
    from softnav.encoders.features import _egocentric, _egocentric_extent, _egocentric_offsets

    n, cap = len(objects), cfg.points_per_object
    points, mask, box = np.zeros((n, cap, 6), np.float32), np.zeros((n, cap), bool), np.zeros((n, 7), np.float32)
    for i, obj in enumerate(objects):
        pts, cols, centre = np.asarray(obj.points), np.asarray(obj.colors), np.asarray(obj.center, np.float64)
        if len(pts) > cap:
            keep = np.linspace(0, len(pts) - 1, cap).round().astype(np.int64)
            pts, cols = pts[keep], cols[keep]
        m = len(pts)
        points[i, :m, :3] = _egocentric_offsets(pts.astype(np.float64) - centre, pose)
        points[i, :m, 3:] = np.asarray(cols, np.float32) / 255.0
        mask[i, :m] = True
        ego = _egocentric(centre, pose)
        size = _egocentric_extent(np.asarray(obj.size, np.float64), pose)
        box[i] = [*ego, *size, float(np.hypot(ego[0], ego[2]))]
    feats = np.zeros((len(frontiers), 9), np.float32)
    crops = np.zeros((len(frontiers), cfg.crop_channels, cfg.crop_size, cfg.crop_size), np.uint8)
    for i, fr in enumerate(frontiers):
        ego = _egocentric(np.asarray(fr.waypoint, np.float64), pose)
        centroid = _egocentric(np.asarray(fr.centroid, np.float64), pose)
        feats[i] = [*ego, float(np.hypot(ego[0], ego[2])), fr.extent, fr.unknown_area, *centroid]
        offsets = (np.arange(cfg.crop_size) + 0.5 - cfg.crop_size / 2.0) * cfg.crop_resolution
        f_grid, r_grid = np.meshgrid(offsets[::-1], offsets, indexing="ij")
        world = (np.asarray(fr.waypoint, np.float64)[None, None, :] + r_grid[..., None] * right_vector(pose.yaw)
                 + f_grid[..., None] * forward_vector(pose.yaw))  # fmt: skip
        cells = grid.world_to_cell(world)
        rows, cols = np.clip(cells[..., 0], 0, grid.rows - 1), np.clip(cells[..., 1], 0, grid.cols - 1)
        crops[i] = ((maps[:, rows, cols] != 0) & grid.in_bounds(cells)[None]).astype(np.uint8)
    return points, mask, box, feats, crops


def test_features_of_all_entities_at_once_equal_entity_by_entity(scene) -> None:
    frontiers, objects, maps, grid = scene
    rng = np.random.default_rng(3)
    cap = SMALL_FEATURES.points_per_object
    for i, count in enumerate((1, cap - 1, cap, cap + 1, 5 * cap)):  # padded, full and subsampled objects
        obj = make_object(rng, 40 + i, i % 6, POSE)
        pts = rng.uniform(-0.4, 0.4, (count, 3)).astype(np.float32) + np.asarray(obj.center, np.float32)
        objects = [*objects, dataclasses.replace(obj, points=pts, colors=rng.integers(0, 256, (count, 3), np.uint8))]
    for pose in (POSE, Pose((-3.0, 0.1, 2.0), -2.4)):
        got = scene_features(frontiers, objects, maps, grid, pose, SMALL_FEATURES)
        want = _per_entity_reference(frontiers, objects, maps, grid, pose, SMALL_FEATURES)
        for a, b in zip((got.object_points, got.object_point_mask, got.object_box, got.frontier_feats,
                         got.frontier_crops), want, strict=True):  # fmt: skip
            assert a.dtype == b.dtype and np.array_equal(a, b)
    empty = scene_features([], [], maps, grid, POSE, SMALL_FEATURES)
    assert empty.object_points.shape == (0, cap, 6) and empty.frontier_crops.shape[0] == 0
