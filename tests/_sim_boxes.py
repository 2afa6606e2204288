"""Box-built SceneMeshes for the renderer and navigation tests and the benchmarks' fallback.

The home generator lives elsewhere; these scenes are small enough to reason about by hand
(a wall at a known distance, a doorway of a known width) and need nothing but numpy.
"""

from __future__ import annotations

import numpy as np

from softnav.sim.scene_mesh import CEILING, FLOOR, OBJECT, WALL, SceneMesh

_BOX_FACES = np.array(
    [
        [0, 2, 1], [0, 3, 2],  # -z side
        [4, 5, 6], [4, 6, 7],  # +z side
        [0, 1, 5], [0, 5, 4],  # -y (bottom)
        [3, 7, 6], [3, 6, 2],  # +y (top)
        [0, 4, 7], [0, 7, 3],  # -x side
        [1, 2, 6], [1, 6, 5],  # +x side
    ],
    dtype=np.int32,
)  # fmt: skip


def box(
    lo: tuple[float, float, float], hi: tuple[float, float, float], color, kind: int, instance: int = 0
) -> SceneMesh:
    """A closed axis-aligned box: 12 triangles, all of one colour, kind and instance."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    vertices = np.array(
        [
            [x0, y0, z0],
            [x1, y0, z0],
            [x1, y1, z0],
            [x0, y1, z0],
            [x0, y0, z1],
            [x1, y0, z1],
            [x1, y1, z1],
            [x0, y1, z1],
        ],
        dtype=np.float32,
    )
    n = len(_BOX_FACES)
    return SceneMesh(
        vertices=vertices,
        faces=_BOX_FACES.copy(),
        face_colors=np.tile(np.asarray(color, np.uint8), (n, 1)),
        face_kind=np.full(n, kind, np.uint8),
        face_instance=np.full(n, instance, np.int32),
    )


def quad_y(x0: float, x1: float, z0: float, z1: float, y: float, color, kind: int) -> SceneMesh:
    """A horizontal rectangle (a floor or a ceiling) at height y."""
    vertices = np.array([[x0, y, z0], [x1, y, z0], [x1, y, z1], [x0, y, z1]], dtype=np.float32)
    return SceneMesh(
        vertices=vertices,
        faces=np.array([[0, 2, 1], [0, 3, 2]], np.int32),
        face_colors=np.tile(np.asarray(color, np.uint8), (2, 1)),
        face_kind=np.full(2, kind, np.uint8),
        face_instance=np.zeros(2, np.int32),
    )


def table(x: float, z: float, instance: int, size: float = 0.8, height: float = 0.75) -> list[SceneMesh]:
    """A table: a top slab on four legs, all one instance."""
    half, leg = size / 2.0, 0.05
    parts = [box((x - half, height - 0.05, z - half), (x + half, height, z + half), (150, 100, 60), OBJECT, instance)]
    for sx in (-1, 1):
        for sz in (-1, 1):
            cx, cz = x + sx * (half - leg), z + sz * (half - leg)
            parts.append(
                box((cx - leg, 0.0, cz - leg), (cx + leg, height - 0.05, cz + leg), (120, 80, 50), OBJECT, instance)
            )
    return parts


WALL_H, WALL_T = 2.6, 0.1
WALL_COLOR, FLOOR_COLOR, CEIL_COLOR = (200, 200, 190), (140, 120, 100), (235, 235, 235)


def walls_x(z: float, x0: float, x1: float, doors: list[tuple[float, float]] = ()) -> list[SceneMesh]:
    """A wall along x at z, from x0 to x1, with door openings (x_from, x_to) and lintels above them."""
    parts, cursor = [], x0
    for a, b in sorted(doors):
        if a > cursor:
            parts.append(box((cursor, 0.0, z - WALL_T / 2), (a, WALL_H, z + WALL_T / 2), WALL_COLOR, WALL))
        parts.append(box((a, 2.1, z - WALL_T / 2), (b, WALL_H, z + WALL_T / 2), WALL_COLOR, WALL))
        cursor = b
    if x1 > cursor:
        parts.append(box((cursor, 0.0, z - WALL_T / 2), (x1, WALL_H, z + WALL_T / 2), WALL_COLOR, WALL))
    return parts


def walls_z(x: float, z0: float, z1: float, doors: list[tuple[float, float]] = ()) -> list[SceneMesh]:
    """A wall along z at x, from z0 to z1, with door openings (z_from, z_to)."""
    parts, cursor = [], z0
    for a, b in sorted(doors):
        if a > cursor:
            parts.append(box((x - WALL_T / 2, 0.0, cursor), (x + WALL_T / 2, WALL_H, a), WALL_COLOR, WALL))
        parts.append(box((x - WALL_T / 2, 2.1, a), (x + WALL_T / 2, WALL_H, b), WALL_COLOR, WALL))
        cursor = b
    if z1 > cursor:
        parts.append(box((x - WALL_T / 2, 0.0, cursor), (x + WALL_T / 2, WALL_H, z1), WALL_COLOR, WALL))
    return parts


def shell(x0: float, x1: float, z0: float, z1: float) -> list[SceneMesh]:
    """Floor and ceiling over a rectangle."""
    return [quad_y(x0, x1, z0, z1, 0.0, FLOOR_COLOR, FLOOR), quad_y(x0, x1, z0, z1, WALL_H, CEIL_COLOR, CEILING)]


def two_rooms(door: bool = True, with_table: bool = True) -> SceneMesh:
    """Two 4 x 4 m rooms side by side (x in [0, 8], z in [0, 4]); the shared wall at x = 4 has a
    0.9 m doorway at z in [1.55, 2.45] when `door`, and room A holds a table (instance 1) at (2, 2)."""
    parts = shell(0.0, 8.0, 0.0, 4.0)
    parts += walls_x(0.0, -0.05, 8.05) + walls_x(4.0, -0.05, 8.05)
    parts += walls_z(0.0, 0.0, 4.0) + walls_z(8.0, 0.0, 4.0)
    parts += walls_z(4.0, 0.0, 4.0, [(1.55, 2.45)] if door else [])
    if with_table:
        parts += table(2.0, 2.0, instance=1)
    return SceneMesh.concatenate(parts)


def six_rooms(seed: int = 0) -> SceneMesh:
    """A 3 x 2 grid of 4 x 4 m rooms joined by doorways, each with a few boxes of furniture."""
    rng = np.random.default_rng(seed)
    size, nx, nz = 4.0, 3, 2
    parts = shell(0.0, nx * size, 0.0, nz * size)
    for j in range(nz + 1):
        doors = [(i * size + 1.55, i * size + 2.45) for i in range(nx)] if 0 < j < nz else []
        parts += walls_x(j * size, -0.05, nx * size + 0.05, doors)
    for i in range(nx + 1):
        doors = [(j * size + 1.55, j * size + 2.45) for j in range(nz)] if 0 < i < nx else []
        parts += walls_z(i * size, 0.0, nz * size, doors)
    instance = 1
    for i in range(nx):
        for j in range(nz):
            x0, z0 = i * size, j * size
            parts += table(x0 + 1.2, z0 + 1.2, instance)
            instance += 1
            for _ in range(3):
                w, d, h = rng.uniform(0.3, 0.9, 3) * (1.0, 1.0, 1.6)
                cx, cz = x0 + rng.uniform(2.3, 3.4), z0 + rng.uniform(0.6, 3.4)
                colour = rng.integers(40, 230, 3)
                parts.append(box((cx - w / 2, 0.0, cz - d / 2), (cx + w / 2, h, cz + d / 2), colour, OBJECT, instance))
                instance += 1
    return SceneMesh.concatenate(parts)
