"""The geometric segmenter: object instances from depth + RGB + pose, scored against the renderer's ids."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from _sim_boxes import six_rooms

from softnav.geometry import Intrinsics, camera_to_world
from softnav.mapping.config import MappingConfig, PerceptionConfig
from softnav.mapping.segmenter import GeometricSegmenter, check_perception, label_overlap
from softnav.policy.protocol import MapState
from softnav.sim.render import Renderer
from softnav.types import Frame

INTRINSICS = Intrinsics(180, 320, math.radians(42.0))
CFG = PerceptionConfig(segmenter="geometric")


@pytest.fixture(scope="module")
def renderer() -> Renderer:
    return Renderer(six_rooms(seed=0))


def frame_at(renderer: Renderer, x: float, z: float, yaw: float, tilt: float = 0.0) -> Frame:
    pose = camera_to_world(np.array([x, 0.0, z]), yaw, tilt, 1.31)
    obs = renderer.render(pose, INTRINSICS)
    return Frame(obs["rgb"], obs["depth"][..., 0], obs["semantic"], pose, INTRINSICS.hfov)


def blind(frame: Frame) -> Frame:
    """The frame as a camera gives it: no instance ids."""
    return dataclasses.replace(frame, semantic=None)


VIEWS = [
    (0.6, 3.5, math.radians(-60.0), -0.3),
    (2.0, 6.5, math.radians(-100.0), -0.4),
    (6.0, 0.6, math.radians(200.0), -0.3),
]


def test_recovers_the_objects_of_rendered_frames_without_instance_ids(renderer: Renderer) -> None:
    scores = []
    for x, z, yaw, tilt in VIEWS:
        frame = frame_at(renderer, x, z, yaw, tilt)
        labels = GeometricSegmenter(CFG).segment(blind(frame), floor_y=0.0)
        scores.append(label_overlap(labels, frame.semantic, min_pixels=200))
    instances = sum(s["instances"] for s in scores)
    assert instances >= 6, scores  # the views see several objects
    recall = sum(s["recall"] * s["instances"] for s in scores) / instances
    assert recall >= 0.6, scores  # 0.69 when written: 9 of 13 objects at IoU >= 0.5
    assert np.mean([s["mean_iou"] for s in scores]) >= 0.6, scores
    # floor, walls and ceiling are removed (0.09 when written: a wall's end seen through a door remains)
    assert np.mean([s["on_structure"] for s in scores]) < 0.15, scores


def test_floor_walls_and_ceiling_alone_give_no_instance(renderer: Renderer) -> None:
    frame = frame_at(renderer, 1.0, 0.6, math.radians(90.0), 0.4)  # facing the wall at x = 0, looking up
    assert np.all(frame.semantic == 0)  # the view holds structure only
    assert not GeometricSegmenter(CFG).segment(blind(frame), floor_y=0.0).any()


def test_an_object_keeps_its_key_across_frames(renderer: Renderer) -> None:
    seg = GeometricSegmenter(CFG)
    first = frame_at(renderer, 0.6, 3.5, math.radians(-60.0), -0.3)
    second = frame_at(renderer, 0.8, 3.4, math.radians(-75.0), -0.3)  # a step and a small turn later
    keys = [seg.segment(blind(f), floor_y=0.0) for f in (first, second)]
    matched = 0
    for tid in np.unique(first.semantic[first.semantic > 0]):
        a, b = keys[0][first.semantic == tid], keys[1][second.semantic == tid]
        if (a > 0).sum() < 200 or (b > 0).sum() < 200:
            continue
        assert np.bincount(a[a > 0]).argmax() == np.bincount(b[b > 0]).argmax(), tid
        matched += 1
    assert matched >= 2


def test_map_state_fills_the_object_bank_from_geometric_segments(renderer: Renderer) -> None:
    frame = frame_at(renderer, 0.6, 3.5, math.radians(-60.0), -0.3)
    truth = {int(t) for t, n in zip(*np.unique(frame.semantic, return_counts=True), strict=True) if t and n >= 200}
    state = MapState(MappingConfig(), np.array([0.6, 0.0, 3.5]), floor_y=0.0, perception=CFG)
    state.integrate(blind(frame))
    objects = state.bank.objects()
    assert len(truth) - 1 <= len(objects) <= len(truth) + 1
    assert all(obj.bbox_min[1] >= -0.2 and obj.bbox_max[1] <= 2.3 for obj in objects)


def test_bad_settings_name_the_setting() -> None:
    with pytest.raises(ValueError, match=r"perception\.segmenter 'sam'"):
        check_perception(PerceptionConfig(segmenter="sam"))
    with pytest.raises(ValueError, match=r"perception\.fusion_overlap"):
        check_perception(dataclasses.replace(CFG, fusion_overlap=0.0))
    with pytest.raises(ValueError, match=r"perception\.stride"):
        GeometricSegmenter(dataclasses.replace(CFG, stride=0))


def test_labelling_on_the_doubled_grid_joins_exactly_the_joined_pairs() -> None:
    """`_components` against a graph search over the same joins, on random masks and joins."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from softnav.mapping.segmenter import _components

    rng = np.random.default_rng(0)
    for _ in range(20):
        h, w = rng.integers(2, 30, size=2)
        keep = rng.random((h, w)) < 0.8
        right, down = rng.random((h, w - 1)) < 0.6, rng.random((h - 1, w)) < 0.6
        got = _components(keep, right, down)
        index = np.arange(h * w).reshape(h, w)
        join_r, join_d = right & keep[:, :-1] & keep[:, 1:], down & keep[:-1] & keep[1:]
        rows = np.concatenate([index[:, :-1][join_r], index[:-1][join_d]])
        cols = np.concatenate([index[:, 1:][join_r], index[1:][join_d]])
        graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(h * w, h * w))
        _, want = connected_components(graph, directed=False)
        want = want.reshape(h, w)
        assert ((got > 0) == keep).all()
        for label in np.unique(got[keep]):  # one component each way: the same partition of keep
            assert len(np.unique(want[got == label])) == 1
        assert len(np.unique(got[keep])) == len(np.unique(want[keep]))


def test_grouped_statistics_are_numpys() -> None:
    """The wall test's per-plane percentiles and median are np.percentile's and np.median's, to the bit."""
    from softnav.mapping.segmenter import _grouped_percentiles, _median_at_most

    rng = np.random.default_rng(1)
    label = rng.integers(0, 12, size=500)
    values = np.round(rng.normal(0.2, 0.1, size=500), 2)  # rounded: ties, and values at the limit
    lo, hi = _grouped_percentiles(label, values, 12, (2, 98))
    for group in range(12):
        mine = values[label == group]
        assert lo[group] == np.percentile(mine, 2) and hi[group] == np.percentile(mine, 98)
        for limit in (0.1, 0.2, 0.25):
            assert _median_at_most(label, values, 12, limit)[group] == (np.median(mine) <= limit)
    even = np.array([0.1, 0.3, 0.15, 0.25])  # middle two straddle 0.2: the median is their mean
    assert _median_at_most(np.zeros(4, np.int64), even, 1, 0.2)[0] == (np.median(even) <= 0.2)
