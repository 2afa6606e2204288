"""Home meshes: face kinds, instance ids, triangle budget, deterministic GLB that reloads."""

from __future__ import annotations

import io
import time

import numpy as np
import pytest
import trimesh

from softnav.sim.homes import HomeSpec, generate_home
from softnav.sim.mesh import build_mesh, export_glb, glb_bytes, object_parts
from softnav.sim.scene_mesh import CEILING, FLOOR, OBJECT, WALL


@pytest.fixture(scope="module")
def home() -> HomeSpec:
    for i in range(50):
        h = generate_home(f"mesh_{i}", "val_seen_synonyms", 0)
        if len(h.rooms) == 6:
            return h
    raise AssertionError("no 6-room home in 50 seeds")


def test_face_kinds_and_instances(home: HomeSpec) -> None:
    m = build_mesh(home)
    v = m.vertices[m.faces]
    floor, ceil, wall, obj = (m.face_kind == k for k in (FLOOR, CEILING, WALL, OBJECT))
    assert floor.any() and ceil.any() and wall.any() and obj.any()
    assert np.all(v[floor][..., 1] == 0.0)
    assert np.allclose(v[ceil][..., 1], home.wall_height)
    assert np.all(m.face_instance[~obj] == 0) and np.all(m.face_instance[obj] >= 1)
    assert set(np.unique(m.face_instance[obj]).tolist()) == {o.instance_id for o in home.objects}
    normals = np.cross(v[floor][:, 1] - v[floor][:, 0], v[floor][:, 2] - v[floor][:, 0])
    assert np.all(normals[:, 1] > 0), "floor faces point up"
    assert np.isclose(np.abs(normals[:, 1]).sum() / 2, home.area, rtol=1e-4), "floor covers the rooms exactly"


def test_object_faces_stay_in_their_boxes(home: HomeSpec) -> None:
    m = build_mesh(home)
    for o in home.objects:
        lo, hi = o.bounds()
        pts = m.vertices[m.faces[m.face_instance == o.instance_id]].reshape(-1, 3)
        assert np.all(pts >= lo - 1e-4) and np.all(pts <= hi + 1e-4), o.category
        assert all(len(f) for _, f, _ in object_parts(o))


def test_triangle_budget_and_speed(home: HomeSpec) -> None:
    t = time.perf_counter()
    m = build_mesh(home)
    assert time.perf_counter() - t < 0.5
    assert 2_000 <= len(m.faces) <= 20_000, len(m.faces)


def test_glb_is_deterministic_and_reloads(home: HomeSpec, tmp_path) -> None:
    path = export_glb(home, tmp_path / "home.glb")
    data = path.read_bytes()
    assert data == glb_bytes(HomeSpec.from_json(home.to_json()))
    scene = trimesh.load(io.BytesIO(data), file_type="glb", force="scene")
    m = build_mesh(home)
    assert sum(len(g.faces) for g in scene.geometry.values()) == len(m.faces)
    names = set(scene.geometry)
    assert {"floor", "ceiling", "wall"} <= names
    first = home.objects[0]
    key = f"object_{first.instance_id:04d}_{first.category.replace(' ', '_')}"
    geom = scene.geometry[key]
    want = m.face_colors[m.face_instance == first.instance_id]
    got = geom.visual.vertex_colors[geom.faces[:, 0], :3]
    assert np.array_equal(np.sort(got, axis=0), np.sort(want, axis=0))
