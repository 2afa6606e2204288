"""Procedural homes: determinism, layout, furnishing rules, split vocabulary, JSON."""

from __future__ import annotations

import json
import math
import time
from collections import deque

import numpy as np
import pytest
from scipy import ndimage

from softnav.sim.config import HomeConfig
from softnav.sim.homes import AGENT_HEIGHT, HomeSpec, door_zones, generate_home
from softnav.sim.vocabulary import ON, SPLITS, evaluation_only_categories, goal_categories

CFG = HomeConfig()


@pytest.fixture(scope="module")
def homes() -> list[HomeSpec]:
    return [generate_home(f"{split}_{i:02d}", split, 7, CFG) for split in SPLITS for i in range(4)]


def test_same_seed_same_bytes_other_seed_other_home() -> None:
    a = generate_home("scene_a", "train", 1).to_json()
    assert a == generate_home("scene_a", "train", 1).to_json()
    assert a != generate_home("scene_a", "train", 2).to_json()
    assert a != generate_home("scene_b", "train", 1).to_json()


def test_generation_is_fast() -> None:
    t = time.perf_counter()
    for i in range(8):
        generate_home(f"speed_{i}", "val_unseen", 0)
    assert (time.perf_counter() - t) / 8 < 0.5


def test_room_count_and_area(homes: list[HomeSpec]) -> None:
    for h in homes:
        assert CFG.min_rooms <= len(h.rooms) <= CFG.max_rooms
        assert 10.0 * CFG.min_rooms * 0.9 <= h.area <= 17.0 * CFG.max_rooms * 1.1, h.area
        assert len({r.type for r in h.rooms}) >= 4
        for r in h.rooms:
            assert min(r.rect[2] - r.rect[0], r.rect[3] - r.rect[1]) >= CFG.min_room_side - 1e-9


def test_homes_of_more_rooms_than_room_types_repeat_types() -> None:
    home = generate_home("big_home", "val_unseen", 3, HomeConfig(min_rooms=12, max_rooms=12))
    assert len(home.rooms) == 12
    assert {"living_room", "kitchen", "bathroom", "bedroom"} <= {r.type for r in home.rooms}


def test_rooms_tile_without_overlap(homes: list[HomeSpec]) -> None:
    for h in homes:
        x0, z0, x1, z1 = h.bounds()
        assert math.isclose(h.area, (x1 - x0) * (z1 - z0), rel_tol=1e-6)
        for i, a in enumerate(h.rooms):
            for b in h.rooms[i + 1 :]:
                assert not (a.rect[0] < b.rect[2] - 1e-6 and b.rect[0] < a.rect[2] - 1e-6
                            and a.rect[1] < b.rect[3] - 1e-6 and b.rect[1] < a.rect[3] - 1e-6)  # fmt: skip


def test_doors_sit_on_shared_walls_and_connect_all_rooms(homes: list[HomeSpec]) -> None:
    for h in homes:
        adj: dict[int, set[int]] = {r.index: set() for r in h.rooms}
        for d in h.doors:
            a, b = (h.rooms[i].rect for i in d.rooms)
            lo, hi = d.span()
            if d.normal == "x":
                x = d.center[0]
                assert {round(x, 6)} <= {round(v, 6) for v in (a[0], a[2])} & {round(v, 6) for v in (b[0], b[2])}
                assert max(a[1], b[1]) < lo and hi < min(a[3], b[3])
            else:
                z = d.center[1]
                assert {round(z, 6)} <= {round(v, 6) for v in (a[1], a[3])} & {round(v, 6) for v in (b[1], b[3])}
                assert max(a[0], b[0]) < lo and hi < min(a[2], b[2])
            adj[d.rooms[0]].add(d.rooms[1])
            adj[d.rooms[1]].add(d.rooms[0])
        seen, todo = {0}, deque([0])
        while todo:
            for nxt in adj[todo.popleft()] - seen:
                seen.add(nxt)
                todo.append(nxt)
        assert seen == set(adj), f"{h.scene_id}: rooms {set(adj) - seen} unreachable"


def test_objects_inside_rooms_unique_and_not_overlapping(homes: list[HomeSpec]) -> None:
    for h in homes:
        ids = [o.instance_id for o in h.objects]
        assert len(set(ids)) == len(ids) and min(ids) >= 1
        boxes = {o.instance_id: o.bounds() for o in h.objects}
        for o in h.objects:
            ix0, iz0, ix1, iz1 = h.rooms[o.room].interior(h.wall_thickness)
            lo, hi = boxes[o.instance_id]
            assert ix0 - 1e-6 <= lo[0] and hi[0] <= ix1 + 1e-6 and iz0 - 1e-6 <= lo[2] and hi[2] <= iz1 + 1e-6
            assert lo[1] >= -1e-6 and hi[1] <= h.wall_height + 1e-6
        for i, a in enumerate(h.objects):
            for b in h.objects[i + 1 :]:
                if a.instance_id in (b.support,) or b.instance_id in (a.support,):
                    continue
                (alo, ahi), (blo, bhi) = boxes[a.instance_id], boxes[b.instance_id]
                assert not (np.all(alo < bhi - 1e-6) and np.all(blo < ahi - 1e-6)), (a.category, b.category)


def test_objects_on_supports_rest_on_them(homes: list[HomeSpec]) -> None:
    n_on = 0
    for h in homes:
        for o in h.objects:
            if o.placement != ON:
                assert o.support == 0
                continue
            n_on += 1
            s = h.object(o.support)
            assert s.room == o.room and s.support == 0
            lo, _ = o.bounds()
            slo, shi = s.bounds()
            assert slo[1] < lo[1] <= shi[1] + 1e-3
            fx0, fz0, fx1, fz1 = o.footprint()
            assert slo[0] - 1e-6 <= fx0 and fx1 <= shi[0] + 1e-6 and slo[2] - 1e-6 <= fz0 and fz1 <= shi[2] + 1e-6
    assert n_on >= len(homes)  # supports are used, not just declared


def test_door_openings_clear(homes: list[HomeSpec]) -> None:
    for h in homes:
        for r in h.rooms:
            for z in door_zones(h.rooms, h.doors, r.index, CFG.door_clearance):
                for o in h.objects:
                    f = o.footprint()
                    assert not (f[0] < z[2] and z[0] < f[2] and f[1] < z[3] and z[1] < f[3]), (h.scene_id, o.category)


def _free_grid(h: HomeSpec, res: float = 0.05) -> tuple[np.ndarray, tuple[float, float]]:
    """Independent check: walls (minus door openings) and body-height objects as obstacles."""
    x0, z0, x1, z1 = h.bounds()
    shape = (round((z1 - z0) / res) + 1, round((x1 - x0) / res) + 1)
    rows, cols = np.mgrid[0 : shape[0], 0 : shape[1]]
    px, pz = x0 + (cols + 0.5) * res, z0 + (rows + 0.5) * res
    blocked = np.zeros(shape, bool)
    t = h.wall_thickness / 2
    for r in h.rooms:
        rx0, rz0, rx1, rz1 = r.rect
        inside_x, inside_z = (px >= rx0 - t) & (px <= rx1 + t), (pz >= rz0 - t) & (pz <= rz1 + t)
        for line in (rx0, rx1):
            blocked |= (np.abs(px - line) <= t) & inside_z
        for line in (rz0, rz1):
            blocked |= (np.abs(pz - line) <= t) & inside_x
    for d in h.doors:
        lo, hi = d.span()
        if d.normal == "x":
            blocked &= ~((np.abs(px - d.center[0]) <= t + 1e-6) & (pz >= lo) & (pz <= hi))
        else:
            blocked &= ~((np.abs(pz - d.center[1]) <= t + 1e-6) & (px >= lo) & (px <= hi))
    blocked |= (px <= x0 + t) | (px >= x1 - t) | (pz <= z0 + t) | (pz >= z1 - t)
    for o in h.objects:
        if o.bounds()[0][1] < AGENT_HEIGHT:
            f = o.footprint()
            blocked |= (px >= f[0]) & (px <= f[2]) & (pz >= f[1]) & (pz <= f[3])
    return blocked, (x0, z0)


def test_clear_paths_link_every_door_and_reach_every_object(homes: list[HomeSpec]) -> None:
    res = 0.05
    for h in homes:
        blocked, (x0, z0) = _free_grid(h, res)
        free = ndimage.distance_transform_edt(~blocked) * res >= CFG.clear_path / 2 - res
        labels, _ = ndimage.label(free)
        seeds = set()
        for d in h.doors:
            cx, cz = d.center
            for s in (-0.5, 0.5):
                px, pz = (cx + s, cz) if d.normal == "x" else (cx, cz + s)
                seeds.add(int(labels[int((pz - z0) / res), int((px - x0) / res)]))
        assert 0 not in seeds and len(seeds) == 1, f"{h.scene_id}: doors not linked by a {CFG.clear_path} m path"
        comp = labels == seeds.pop()
        for o in h.objects:
            if o.placement == ON:
                continue
            f = o.footprint()
            m = 1.0
            r0, r1 = max(0, int((f[1] - m - z0) / res)), int((f[3] + m - z0) / res) + 1
            c0, c1 = max(0, int((f[0] - m - x0) / res)), int((f[2] + m - x0) / res) + 1
            assert comp[r0:r1, c0:c1].any(), f"{h.scene_id}: {o.category} out of reach"


def test_split_vocabulary_rules(homes: list[HomeSpec]) -> None:
    seen = set(goal_categories("val_seen"))
    for h in homes:
        cats = set(h.categories())
        if h.split == "val_seen":
            assert cats <= seen
        elif h.split == "train":
            assert cats <= set(goal_categories("train")) and not cats & set(evaluation_only_categories())
        else:
            goals = set(goal_categories(h.split))
            assert cats <= goals | seen
            assert len(cats & goals) >= CFG.min_goal_categories
            assert cats & seen, "evaluation homes hold seen-category distractors"


def test_json_round_trip(homes: list[HomeSpec]) -> None:
    for h in homes[::3]:
        text = h.to_json()
        back = HomeSpec.from_json(text)
        assert back == h and back.to_json() == text
        assert list(json.loads(text)) == sorted(json.loads(text))


def test_bad_inputs_raise_clear_errors(homes: list[HomeSpec]) -> None:
    with pytest.raises(ValueError, match="unknown split 'test'"):
        generate_home("x", "test", 0)
    with pytest.raises(ValueError, match="not valid JSON"):
        HomeSpec.from_json("{rooms: [")
    data = json.loads(homes[0].to_json())
    del data["objects"][0]["center"]
    with pytest.raises(ValueError, match=r"objects\[0\] lacks key 'center'"):
        HomeSpec.from_json(json.dumps(data))
    data = json.loads(homes[0].to_json())
    data["rooms"][0]["rect"] = [0, 1]
    with pytest.raises(ValueError, match=r"rooms\[0\]\.rect"):
        HomeSpec.from_json(json.dumps(data))
    with pytest.raises(ValueError, match="objects_per_room"):
        generate_home("x", "train", 0, HomeConfig(objects_per_room=(5, 2)))
