"""Turn a `HomeSpec` into the triangle soup the renderer and the navigability grid read, or a GLB.

Structure is floor quads at y = 0 (FLOOR), ceiling quads at the wall height (CEILING) and wall
slabs centred on each room boundary, with gaps and lintels at door openings (WALL). Each object
is a few boxes and cylinders drawn inside its box by its shape family, so that two categories of
one family share a silhouette and differ in colour and proportion; every face carries its
object's instance id. Shape proportions come from `appearance.py`, which also tells the placer
where a sofa's seat is.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import cache
from pathlib import Path

import numpy as np

from softnav.sim.appearance import BED_HEAD, CHAIR_BACK, SEAT_HEIGHT, SOFA_BACK
from softnav.sim.homes import HomeObject, HomeSpec, quarter_cos_sin
from softnav.sim.scene_mesh import CEILING, FLOOR, OBJECT, WALL, SceneMesh

Part = tuple[np.ndarray, np.ndarray, tuple[int, int, int]]  # vertices, faces, colour
RGB = tuple[int, int, int]
SECTIONS = 16  # sides of a cylinder
TILE = 0.5  # floor tile size: a faint checker gives the floor visual texture for motion cues


@cache
def _unit_box() -> tuple[np.ndarray, np.ndarray]:
    """Corners of [0, 1]^3 and 12 outward-facing triangles."""
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64)
    f = np.array(
        [
            [0, 1, 3], [0, 3, 2],  # -x
            [4, 6, 7], [4, 7, 5],  # +x
            [0, 4, 5], [0, 5, 1],  # -y
            [2, 3, 7], [2, 7, 6],  # +y
            [0, 2, 6], [0, 6, 4],  # -z
            [1, 5, 7], [1, 7, 3],  # +z
        ],
        dtype=np.int64,
    )  # fmt: skip
    return v, f


def box(lo: tuple[float, float, float], hi: tuple[float, float, float], color: RGB) -> Part:
    v, f = _unit_box()
    lo_a = np.asarray(lo, dtype=np.float64)
    return lo_a + v * (np.asarray(hi, dtype=np.float64) - lo_a), f, color


def frustum(x: float, z: float, y0: float, y1: float, r0: float, r1: float, color: RGB) -> Part:
    """A capped cylinder (or cone frustum) about a vertical axis, outward winding."""
    n = SECTIONS
    a = 2.0 * math.pi * np.arange(n) / n
    ring = np.stack([np.cos(a), np.zeros(n), np.sin(a)], axis=1)
    bottom = ring * r0 + [x, y0, z]
    top = ring * r1 + [x, y1, z]
    v = np.concatenate([bottom, top, [[x, y0, z], [x, y1, z]]])
    i = np.arange(n)
    j = (i + 1) % n
    b_c, t_c = 2 * n, 2 * n + 1
    faces = np.concatenate(
        [
            np.stack([i, n + j, j], axis=1),
            np.stack([i, n + i, n + j], axis=1),
            np.stack([np.full(n, t_c), n + j, n + i], axis=1),
            np.stack([np.full(n, b_c), i, j], axis=1),
        ]
    )
    return v, faces, color


@cache
def _unit_ico() -> tuple[np.ndarray, np.ndarray]:
    """An icosphere (80 faces) of radius 1, for foliage."""
    t = (1.0 + math.sqrt(5.0)) / 2.0
    v = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
         [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]  # fmt: skip
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
         [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
         [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]  # fmt: skip
    verts = [np.array(p, dtype=np.float64) / np.linalg.norm(p) for p in v]
    faces = []
    cache_mid: dict[tuple[int, int], int] = {}

    def mid(a: int, b: int) -> int:
        key = (min(a, b), max(a, b))
        if key not in cache_mid:
            m = verts[a] + verts[b]
            verts.append(m / np.linalg.norm(m))
            cache_mid[key] = len(verts) - 1
        return cache_mid[key]

    for a, b, c in f:
        ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
        faces += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
    return np.array(verts), np.array(faces, dtype=np.int64)


def ellipsoid(center: tuple[float, float, float], radii: tuple[float, float, float], color: RGB) -> Part:
    v, f = _unit_ico()
    return v * np.asarray(radii) + np.asarray(center), f, color


def _darker(c: RGB, k: float = 0.7) -> RGB:
    return (round(c[0] * k), round(c[1] * k), round(c[2] * k))


def _lighter(c: RGB, k: float = 0.4) -> RGB:
    return (round(c[0] + (255 - c[0]) * k), round(c[1] + (255 - c[1]) * k), round(c[2] + (255 - c[2]) * k))


# --------------------------------------------------------------------------- shape families
# Each builder draws inside [-w/2, w/2] x [0, h] x [-d/2, d/2]: front at -z, back at +z.


def _table(w: float, h: float, d: float, c: RGB) -> list[Part]:
    t, leg = min(0.05, 0.12 * h), min(0.07, 0.12 * w, 0.12 * d)
    parts = [box((-w / 2, h - t, -d / 2), (w / 2, h, d / 2), c)]
    for sx in (-1, 1):
        for sz in (-1, 1):
            x, z = sx * (w / 2 - leg / 2), sz * (d / 2 - leg / 2)
            parts.append(box((x - leg / 2, 0, z - leg / 2), (x + leg / 2, h - t, z + leg / 2), _darker(c)))
    return parts


def _chair(w: float, h: float, d: float, c: RGB) -> list[Part]:
    seat, t, leg = SEAT_HEIGHT * h, min(0.06, 0.1 * h), min(0.05, 0.12 * w)
    back = CHAIR_BACK * d
    parts = [
        box((-w / 2, seat - t, -d / 2), (w / 2, seat, d / 2 - back), c),
        box((-w / 2, seat - t, d / 2 - back), (w / 2, h, d / 2), _darker(c, 0.85)),
    ]
    for sx in (-1, 1):
        for z0, z1 in ((-d / 2, -d / 2 + leg), (d / 2 - leg, d / 2)):
            x = sx * (w / 2 - leg / 2)
            parts.append(box((x - leg / 2, 0, z0), (x + leg / 2, seat - t, z1), _darker(c)))
    return parts


def _sofa(w: float, h: float, d: float, c: RGB) -> list[Part]:
    seat, arm, back = SEAT_HEIGHT * h, 0.12 * w, SOFA_BACK * d
    return [
        box((-w / 2 + arm, 0, -d / 2), (w / 2 - arm, seat, d / 2 - back), c),
        box((-w / 2, 0, d / 2 - back), (w / 2, h, d / 2), _darker(c, 0.85)),
        box((-w / 2, 0, -d / 2), (-w / 2 + arm, 0.7 * h, d / 2 - back), _darker(c, 0.75)),
        box((w / 2 - arm, 0, -d / 2), (w / 2, 0.7 * h, d / 2 - back), _darker(c, 0.75)),
    ]


def _bed(w: float, h: float, d: float, c: RGB) -> list[Part]:
    head = BED_HEAD * d
    return [
        box((-w / 2, 0, -d / 2), (w / 2, 0.5 * h, d / 2 - head), _darker(c)),
        box((-w / 2 + 0.02, 0.5 * h, -d / 2 + 0.02), (w / 2 - 0.02, 0.8 * h, d / 2 - head), _lighter(c, 0.6)),
        box((-w / 2, 0, d / 2 - head), (w / 2, h, d / 2), c),
    ]


def _cabinet(w: float, h: float, d: float, c: RGB) -> list[Part]:
    f = min(0.02, 0.08 * d)
    return [
        box((-w / 2, 0, -d / 2 + 2 * f), (w / 2, h, d / 2), c),
        box((-w / 2 + 0.03 * w, 0.06 * h, -d / 2 + f), (-0.01 * w, 0.96 * h, -d / 2 + 2 * f), _lighter(c, 0.25)),
        box((0.01 * w, 0.06 * h, -d / 2 + f), (w / 2 - 0.03 * w, 0.96 * h, -d / 2 + 2 * f), _lighter(c, 0.25)),
        box((-0.06 * w, 0.45 * h, -d / 2), (-0.03 * w, 0.6 * h, -d / 2 + f), _darker(c, 0.5)),
        box((0.03 * w, 0.45 * h, -d / 2), (0.06 * w, 0.6 * h, -d / 2 + f), _darker(c, 0.5)),
    ]


def _shelf(w: float, h: float, d: float, c: RGB) -> list[Part]:
    t = min(0.03, 0.1 * w, 0.2 * h)
    parts = [
        box((-w / 2, 0, -d / 2), (-w / 2 + t, h, d / 2), c),
        box((w / 2 - t, 0, -d / 2), (w / 2, h, d / 2), c),
        box((-w / 2 + t, 0, d / 2 - t), (w / 2 - t, h, d / 2), _darker(c, 0.6)),
    ]
    levels = max(2, min(5, round(h / 0.4) + 1))
    for k in range(levels):
        y = k * (h - t) / (levels - 1)
        parts.append(box((-w / 2 + t, y, -d / 2), (w / 2 - t, y + t, d / 2 - t), _lighter(c, 0.15)))
    return parts


def _appliance(w: float, h: float, d: float, c: RGB) -> list[Part]:
    f = min(0.02, 0.1 * d)
    return [
        box((-w / 2, 0, -d / 2 + f), (w / 2, h, d / 2), _lighter(c, 0.2)),
        box((-0.45 * w, 0.08 * h, -d / 2), (0.45 * w, 0.75 * h, -d / 2 + f), _darker(c, 0.55)),
        box((-0.3 * w, 0.8 * h, -d / 2), (0.3 * w, 0.9 * h, -d / 2 + f), _darker(c, 0.8)),
    ]


def _box_family(w: float, h: float, d: float, c: RGB) -> list[Part]:
    return [
        box((-w / 2, 0, -d / 2), (w / 2, 0.82 * h, d / 2), c),
        box((-w / 2, 0.82 * h, -d / 2), (w / 2, h, d / 2), _darker(c, 0.8)),
    ]


def _vase(w: float, h: float, d: float, c: RGB) -> list[Part]:
    r = min(w, d) / 2
    return [frustum(0, 0, 0, 0.6 * h, 0.6 * r, r, c), frustum(0, 0, 0.6 * h, h, r, 0.55 * r, _darker(c, 0.85))]


def _tub(w: float, h: float, d: float, c: RGB) -> list[Part]:
    rim = min(0.02, 0.05 * h)
    return [
        box((-w / 2, 0, -d / 2), (w / 2, h - rim, d / 2), c),
        box((-w / 2 + 0.08 * w, h - rim, -d / 2 + 0.08 * d), (w / 2 - 0.08 * w, h, d / 2 - 0.08 * d), _lighter(c, 0.7)),
    ]


def _plant(w: float, h: float, d: float, c: RGB) -> list[Part]:
    r = min(w, d) / 2
    return [
        frustum(0, 0, 0, 0.3 * h, 0.45 * r, 0.6 * r, _darker(c, 0.55)),
        ellipsoid((0, 0.65 * h, 0), (w / 2, 0.35 * h, d / 2), c),
    ]


def _lamp(w: float, h: float, d: float, c: RGB) -> list[Part]:
    r = min(w, d) / 2
    return [
        frustum(0, 0, 0, 0.05 * h, 0.6 * r, 0.6 * r, _darker(c, 0.6)),
        frustum(0, 0, 0.05 * h, 0.65 * h, 0.08 * r, 0.08 * r, _darker(c, 0.6)),
        frustum(0, 0, 0.65 * h, h, r, 0.65 * r, _lighter(c, 0.5)),
    ]


def _panel(w: float, h: float, d: float, c: RGB) -> list[Part]:
    f = 0.4 * d
    return [
        box((-w / 2, 0, -d / 2 + f), (w / 2, h, d / 2), _darker(c, 0.5)),
        box((-0.45 * w, 0.06 * h, -d / 2), (0.45 * w, 0.94 * h, -d / 2 + f), c),
    ]


def _rug(w: float, h: float, d: float, c: RGB) -> list[Part]:
    return [
        box((-w / 2, 0, -d / 2), (w / 2, 0.5 * h, d / 2), _darker(c, 0.8)),
        box((-0.42 * w, 0.5 * h, -0.42 * d), (0.42 * w, h, 0.42 * d), c),
    ]


def _cloth(w: float, h: float, d: float, c: RGB) -> list[Part]:
    return [
        box((-w / 2, 0, -d / 2 + 0.3 * d), (w / 2, h, d / 2), c),
        box((-w / 2, 0, -d / 2), (w / 2, 0.25 * h, -d / 2 + 0.3 * d), _darker(c, 0.8)),
    ]


def _pole(w: float, h: float, d: float, c: RGB) -> list[Part]:
    base = min(0.1, 0.1 * h)
    return [
        box((-w / 2, 0, -d / 2), (w / 2, base, d / 2), _darker(c, 0.75)),
        box((-0.35 * w, base, -0.35 * d), (0.35 * w, h, 0.35 * d), c),
    ]


def _rail(w: float, h: float, d: float, c: RGB) -> list[Part]:
    t = min(0.05, 0.5 * w, h)
    bar = min(0.06, h)
    return [
        box((-w / 2, 0, -d / 2), (-w / 2 + t, h, d / 2), _darker(c)),
        box((w / 2 - t, 0, -d / 2), (w / 2, h, d / 2), _darker(c)),
        box((-w / 2 + t, h - bar, -d / 2), (w / 2 - t, h, d / 2), c),
        box((-w / 2 + t, 0.45 * h, -0.3 * d), (w / 2 - t, 0.45 * h + 0.6 * bar, 0.3 * d), c),
    ]


def _window(w: float, h: float, d: float, c: RGB) -> list[Part]:
    t = min(0.06, 0.1 * w, 0.1 * h)
    frame = _darker(c, 0.8)
    glass = (round(0.4 * c[0] + 0.6 * 190), round(0.4 * c[1] + 0.6 * 215), round(0.4 * c[2] + 0.6 * 235))
    return [
        box((-w / 2, 0, -d / 2), (w / 2, t, d / 2), frame),
        box((-w / 2, h - t, -d / 2), (w / 2, h, d / 2), frame),
        box((-w / 2, t, -d / 2), (-w / 2 + t, h - t, d / 2), frame),
        box((w / 2 - t, t, -d / 2), (w / 2, h - t, d / 2), frame),
        box((-t / 4, t, -d / 2), (t / 4, h - t, d / 2), frame),
        box((-w / 2 + t, t, -0.1 * d), (w / 2 - t, h - t, 0.1 * d), glass),
    ]


def _stairs(w: float, h: float, d: float, c: RGB) -> list[Part]:
    k = max(3, min(12, round(h / 0.18)))
    parts = []
    for i in range(k):
        shade = c if i % 2 == 0 else _darker(c, 0.85)
        parts.append(box((-w / 2, 0, -d / 2 + i * d / k), (w / 2, (i + 1) * h / k, d / 2), shade))
    return parts


FAMILY_BUILDERS: dict[str, Callable[[float, float, float, RGB], list[Part]]] = {
    "table": _table,
    "chair": _chair,
    "sofa": _sofa,
    "bed": _bed,
    "cabinet": _cabinet,
    "shelf": _shelf,
    "appliance": _appliance,
    "box": _box_family,
    "vase": _vase,
    "tub": _tub,
    "plant": _plant,
    "lamp": _lamp,
    "panel": _panel,
    "rug": _rug,
    "cloth": _cloth,
    "pole": _pole,
    "rail": _rail,
    "window": _window,
    "stairs": _stairs,
}


def object_parts(obj: HomeObject) -> list[Part]:
    """An object's parts in world coordinates."""
    if obj.family not in FAMILY_BUILDERS:
        raise ValueError(f"object {obj.instance_id} ({obj.category}) has family {obj.family!r}; expected one of"
                         f" {sorted(FAMILY_BUILDERS)}")  # fmt: skip
    w, h, d = obj.size
    c, s = quarter_cos_sin(obj.yaw)
    rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    offset = np.array([obj.center[0], obj.center[1] - h / 2.0, obj.center[2]])
    return [(v @ rot.T + offset, f, col) for v, f, col in FAMILY_BUILDERS[obj.family](w, h, d, obj.color)]


def _quad(x0: float, z0: float, x1: float, z1: float, y: float, up: bool, color: RGB) -> Part:
    v = np.array([[x0, y, z0], [x1, y, z0], [x1, y, z1], [x0, y, z1]], dtype=np.float64)
    f = np.array([[0, 3, 2], [0, 2, 1]] if up else [[0, 1, 2], [0, 2, 3]], dtype=np.int64)
    return v, f, color


def _floor_tiles(rect: tuple[float, float, float, float], color: RGB) -> list[Part]:
    """The room's floor as a checker of TILE squares (clipped at the edges), shade alternating."""
    x0, z0, x1, z1 = rect
    xs = np.unique(np.r_[x0, np.arange(math.ceil(x0 / TILE), math.floor(x1 / TILE) + 1) * TILE, x1].clip(x0, x1))
    zs = np.unique(np.r_[z0, np.arange(math.ceil(z0 / TILE), math.floor(z1 / TILE) + 1) * TILE, z1].clip(z0, z1))
    xs, zs = xs[np.r_[True, np.diff(xs) > 1e-6]], zs[np.r_[True, np.diff(zs) > 1e-6]]
    alt = _darker(color, 0.92)
    parts = []
    for i in range(len(xs) - 1):
        for j in range(len(zs) - 1):
            k = math.floor((xs[i] + 1e-6) / TILE) + math.floor((zs[j] + 1e-6) / TILE)
            parts.append(_quad(xs[i], zs[j], xs[i + 1], zs[j + 1], 0.0, True, color if k % 2 == 0 else alt))
    return parts


def _wall_runs(spec: HomeSpec) -> list[tuple[str, float, float, float]]:
    """Merged wall centre-line runs (normal, line, lo, hi) over all room edges."""
    lines: dict[tuple[str, float], list[tuple[float, float]]] = {}
    for r in spec.rooms:
        x0, z0, x1, z1 = r.rect
        for key, iv in ((("z", z0), (x0, x1)), (("z", z1), (x0, x1)), (("x", x0), (z0, z1)), (("x", x1), (z0, z1))):
            lines.setdefault((key[0], round(key[1], 4)), []).append(iv)
    runs = []
    for (normal, line), ivs in sorted(lines.items()):
        ivs.sort()
        lo, hi = ivs[0]
        for a, b in ivs[1:]:
            if a <= hi + 1e-6:
                hi = max(hi, b)
            else:
                runs.append((normal, line, lo, hi))
                lo, hi = a, b
        runs.append((normal, line, lo, hi))
    return runs


def structure_parts(spec: HomeSpec) -> list[tuple[Part, int]]:
    """Floors, ceilings and walls (with door gaps and lintels), each with its face kind."""
    t, H = spec.wall_thickness / 2.0, spec.wall_height
    out: list[tuple[Part, int]] = []
    for r in spec.rooms:
        x0, z0, x1, z1 = r.rect
        out += [(p, FLOOR) for p in _floor_tiles(r.rect, r.floor_color)]
        out.append((_quad(x0, z0, x1, z1, H, False, spec.ceiling_color), CEILING))
    color = spec.wall_color
    for normal, line, lo, hi in _wall_runs(spec):
        gaps = sorted(
            (*d.span(), d.height)
            for d in spec.doors
            if d.normal == normal and abs((d.center[0] if normal == "x" else d.center[1]) - line) < 1e-4
        )
        pieces, start = [], lo - t
        for g0, g1, gh in gaps:
            pieces.append((start, g0, 0.0))
            pieces.append((g0, g1, gh))  # lintel above the opening
            start = g1
        pieces.append((start, hi + t, 0.0))
        for a, b, y0 in pieces:
            if b - a < 1e-6:
                continue
            if normal == "z":
                part = box((a, y0, line - t), (b, H, line + t), color)
            else:
                part = box((line - t, y0, a), (line + t, H, b), color)
            out.append((part, WALL))
    return out


def _assemble(parts: list[tuple[Part, int, int]]) -> SceneMesh:
    verts, faces, colors, kinds, inst = [], [], [], [], []
    offset = 0
    for (v, f, col), kind, iid in parts:
        verts.append(v)
        faces.append(f + offset)
        offset += len(v)
        colors.append(np.tile(np.asarray(col, dtype=np.uint8), (len(f), 1)))
        kinds.append(np.full(len(f), kind, dtype=np.uint8))
        inst.append(np.full(len(f), iid, dtype=np.int32))
    return SceneMesh(
        vertices=np.concatenate(verts).astype(np.float32),
        faces=np.concatenate(faces).astype(np.int32),
        face_colors=np.concatenate(colors).astype(np.uint8),
        face_kind=np.concatenate(kinds).astype(np.uint8),
        face_instance=np.concatenate(inst).astype(np.int32),
    )


def build_mesh(spec: HomeSpec) -> SceneMesh:
    """The whole home as one SceneMesh: structure first (instance 0), then objects by id."""
    parts: list[tuple[Part, int, int]] = [(p, kind, 0) for p, kind in structure_parts(spec)]
    for obj in spec.objects:
        if obj.instance_id < 1:
            raise ValueError(f"object {obj.category!r} has instance id {obj.instance_id}; expected >= 1")
        parts += [(p, OBJECT, obj.instance_id) for p in object_parts(obj)]
    return _assemble(parts)


def glb_bytes(spec: HomeSpec) -> bytes:
    """A GLB with one node per structure kind and per object (`object_0007_coffee_table`);
    vertices are unshared so each face keeps its own colour."""
    import trimesh

    mesh = build_mesh(spec)
    scene = trimesh.Scene()
    names = {FLOOR: "floor", CEILING: "ceiling", WALL: "wall"}
    cats = {o.instance_id: o.category.replace(" ", "_") for o in spec.objects}
    keys = np.stack([mesh.face_kind.astype(np.int64), mesh.face_instance.astype(np.int64)], axis=1)
    for kind, iid in np.unique(keys, axis=0):
        sel = (mesh.face_kind == kind) & (mesh.face_instance == iid)
        tri = mesh.faces[sel]
        verts = mesh.vertices[tri.reshape(-1)]
        rgba = np.concatenate([np.repeat(mesh.face_colors[sel], 3, axis=0), np.full((len(verts), 1), 255, np.uint8)], 1)
        geom = trimesh.Trimesh(
            vertices=verts, faces=np.arange(len(verts)).reshape(-1, 3), vertex_colors=rgba, process=False
        )
        name = names[int(kind)] if kind != OBJECT else f"object_{int(iid):04d}_{cats[int(iid)]}"
        scene.add_geometry(geom, geom_name=name, node_name=name)
    return scene.export(file_type="glb")


def export_glb(spec: HomeSpec, path: str | Path) -> Path:
    """Write the home as a GLB; the same home always gives the same bytes."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(glb_bytes(spec))
    return path
