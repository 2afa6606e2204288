"""Object bank: fusion of one instance across frames, the capacity cap and eviction order."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from softnav import geometry
from softnav.mapping.config import MappingConfig
from softnav.mapping.object_bank import ObjectBank, voxel_keys
from softnav.types import Frame

W, H = 120, 160
HFOV = math.radians(42.0)


def wall_frame(patches: dict[int, tuple[slice, slice]], x: float = 0.0, distance: float = 2.0) -> Frame:
    """Camera at (x, 0, 0) looking along -z at a flat wall `distance` m away, with id patches."""
    pose = geometry.camera_to_world(np.array([x, 0.0, 0.0]), 0.0, 0.0, 1.31)
    depth = np.full((H, W), distance, np.float32)
    semantic = np.zeros((H, W), np.int32)
    rgb = np.zeros((H, W, 3), np.uint8)
    for ident, (rows, cols) in patches.items():
        semantic[rows, cols] = ident
        rgb[rows, cols] = (ident * 40 % 256, 100, 200)
    return Frame(rgb=rgb, depth=depth, semantic=semantic, camera_to_world=pose, hfov=HFOV)


def bank(**overrides) -> ObjectBank:
    return ObjectBank(dataclasses.replace(MappingConfig(), **overrides))


def expected_points(frame: Frame, ident: int) -> np.ndarray:
    rays = geometry.Intrinsics(W, H, HFOV).ray_directions()
    cam = geometry.depth_to_camera_points(frame.depth, geometry.Intrinsics(W, H, HFOV))
    assert np.allclose(cam, rays * frame.depth[..., None])
    return geometry.transform_points(frame.camera_to_world, cam[frame.semantic == ident])


def test_one_instance_becomes_one_object_with_its_geometry():
    b = bank()
    frame = wall_frame({5: (slice(60, 100), slice(40, 80)), 6: (slice(0, 3), slice(0, 3))})
    b.update(frame, step=3, floor_y=0.0)
    objs = b.objects()
    assert [o.instance_key for o in objs] == [5], "id 6 has 9 pixels (< 20) and background 0 is ignored"
    o = objs[0]
    truth = expected_points(frame, 5)
    assert (o.n_views, o.n_pixels, o.first_seen, o.last_seen) == (1, 1600, 3, 3)
    assert 0 < len(o.points) <= 256 and o.points.dtype == np.float32 and o.colors.shape == (len(o.points), 3)
    assert np.allclose(o.points[:, 2], -2.0, atol=1e-5)
    lo, hi = truth.min(axis=0), truth.max(axis=0)
    assert np.all(o.bbox_min >= lo - 1e-5) and np.all(o.bbox_max <= hi + 1e-5)
    assert np.all(o.bbox_max - o.bbox_min >= (hi - lo) - 0.03), "the sampled box spans the patch"
    assert np.all((o.points >= o.bbox_min - 1e-5) & (o.points <= o.bbox_max + 1e-5))
    assert np.all(o.colors == (200, 100, 200))


def test_two_frames_of_the_same_instance_fuse():
    b = bank()
    first = wall_frame({5: (slice(60, 100), slice(40, 80))})
    second = wall_frame({5: (slice(60, 100), slice(40, 80))}, x=0.5)  # the camera moved right
    b.update(first, 0, 0.0)
    b.update(second, 4, 0.0)
    (o,) = b.objects()
    assert (o.object_id, o.n_views, o.n_pixels, o.first_seen, o.last_seen) == (0, 2, 3200, 0, 4)
    both = np.concatenate([expected_points(first, 5), expected_points(second, 5)])
    assert o.bbox_min[0] == pytest.approx(both[:, 0].min(), abs=0.03)
    assert o.bbox_max[0] == pytest.approx(both[:, 0].max(), abs=0.03)
    assert len(o.points) == 256, "two 0.5 m patches hold more than 256 occupied 2 cm voxels"


def test_subsampling_is_deterministic_and_independent_of_frame_order():
    frames = [wall_frame({5: (slice(40, 120), slice(20, 100))}, x=dx) for dx in (0.0, 0.3, 0.6)]
    a, c = bank(), bank()
    for k, f in enumerate(frames):
        a.update(f, k, 0.0)
    for k, f in enumerate(reversed(frames)):
        c.update(f, k, 0.0)
    pa, pc = a.objects()[0].points, c.objects()[0].points
    assert len(pa) == 256
    # The kept voxels are the same whatever the order; a voxel's point is the first one seen in it.
    ka, kc = voxel_keys(pa.astype(np.float64), 0.02), voxel_keys(pc.astype(np.float64), 0.02)
    assert np.array_equal(np.sort(ka), np.sort(kc))
    again = bank()
    for k, f in enumerate(frames):
        again.update(f, k, 0.0)
    assert np.array_equal(again.objects()[0].points, pa)


def test_capacity_is_never_exceeded_and_eviction_takes_least_recent_then_fewest_views():
    b = bank(bank_capacity=2)
    patch = {k: (slice(10 * k, 10 * k + 8), slice(0, 40)) for k in range(1, 6)}
    b.update(wall_frame({1: patch[1]}), 0, 0.0)
    b.update(wall_frame({2: patch[2]}), 1, 0.0)
    b.update(wall_frame({1: patch[1]}), 2, 0.0)
    b.update(wall_frame({3: patch[3]}), 3, 0.0)  # full: object 2 (seen at step 1) goes
    assert sorted(o.instance_key for o in b.objects()) == [1, 3] and len(b) == 2
    assert b.evicted == [(3, 1, 2)]
    b.update(wall_frame({1: patch[1], 3: patch[3]}), 4, 0.0)  # both seen at step 4; 1 has more views
    b.update(wall_frame({4: patch[4]}), 5, 0.0)
    assert sorted(o.instance_key for o in b.objects()) == [1, 4] and b.evicted[-1] == (5, 2, 3)
    b.update(wall_frame({2: patch[2]}), 6, 0.0)  # an evicted instance returns as a new object
    assert b.get(2).object_id == 4 and len(b) == 2
    assert [o.object_id for o in b.objects()] == sorted(o.object_id for o in b.objects())


def test_objects_in_view_are_never_evicted_the_largest_newcomers_win():
    b = bank(bank_capacity=2)
    b.update(wall_frame({7: (slice(0, 10), slice(0, 10)), 8: (slice(20, 60), slice(0, 40)),
                         9: (slice(80, 100), slice(0, 20))}), 0, 0.0)  # fmt: skip
    assert sorted(o.instance_key for o in b.objects()) == [8, 9] and b.dropped == 1 and b.evicted == []


def test_points_below_the_floor_are_dropped():
    b = bank()
    b.update(wall_frame({5: (slice(60, 100), slice(40, 80))}), 0, floor_y=1.5)
    (o,) = b.objects()
    assert o.bbox_min[1] >= 1.35 - 1e-6, "points more than floor_clearance below the floor are dropped"
    b.update(wall_frame({6: (slice(60, 100), slice(40, 80))}), 1, floor_y=2.0)
    assert b.get(6) is None


def test_bad_inputs_raise_clear_errors():
    good = wall_frame({5: (slice(60, 100), slice(40, 80))})
    b = bank()
    cases = [
        (dataclasses.replace(good, semantic=None), "semantic is None"),
        (dataclasses.replace(good, semantic=good.semantic[:10]), "expected the depth's"),
        (dataclasses.replace(good, semantic=good.semantic.astype(np.float32)), "integer"),
        (dataclasses.replace(good, semantic=-good.semantic), "negative instance ids"),
        (dataclasses.replace(good, rgb=good.rgb[..., :2]), "frame.rgb"),
        (dataclasses.replace(good, depth=np.full_like(good.depth, np.nan)), "NaN"),
        (dataclasses.replace(good, camera_to_world=good.camera_to_world * 2.0), "rigid"),
    ]
    for frame, message in cases:
        with pytest.raises(ValueError, match=message):
            b.update(frame, 0, 0.0)
    with pytest.raises(ValueError, match="step"):
        b.update(good, -1, 0.0)
    with pytest.raises(ValueError, match="floor_y"):
        b.update(good, 0, float("inf"))
    with pytest.raises(ValueError, match="bank_capacity"):
        bank(bank_capacity=0)
    assert len(b) == 0


def test_membership_lookup_matches_isin_for_small_and_huge_ids():
    from softnav.mapping.object_bank import _member

    rng = np.random.default_rng(0)
    for top in (50, 1 << 23):  # a table lookup below 2**22, np.isin above
        ids = rng.integers(0, top, size=500)
        keys = np.unique(rng.choice(ids, size=20))
        assert np.array_equal(_member(ids, keys), np.isin(ids, keys))
        assert np.array_equal(_member(ids, np.zeros(0, np.int64)), np.zeros(500, bool))
