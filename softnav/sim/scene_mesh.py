"""The triangle soup a home is rendered and navigated from.

The home generator (`homes.py`, `mesh.py`) builds it; the renderer, the navigability grid
and the GLB export read it. Every face knows what it belongs to, so one ray cast yields RGB,
depth and instance ids at once, and the navigability grid can tell floor from furniture.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# face_kind values
FLOOR, CEILING, WALL, OBJECT = 0, 1, 2, 3


@dataclass
class SceneMesh:
    """Triangles with per-face colour, kind and instance id (0 for structure, >= 1 objects)."""

    vertices: np.ndarray  # (V, 3) float32, world frame (y up)
    faces: np.ndarray  # (F, 3) int32
    face_colors: np.ndarray  # (F, 3) uint8 albedo
    face_kind: np.ndarray  # (F,) uint8: FLOOR, CEILING, WALL or OBJECT
    face_instance: np.ndarray  # (F,) int32: object instance id, 0 for floor/ceiling/walls

    def __post_init__(self) -> None:
        n = len(self.faces)
        for name in ("face_colors", "face_kind", "face_instance"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"SceneMesh.{name} has {len(getattr(self, name))} rows, expected {n} (one per face)")

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    @staticmethod
    def concatenate(parts: list[SceneMesh]) -> SceneMesh:
        offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
        return SceneMesh(
            vertices=np.concatenate([p.vertices for p in parts]).astype(np.float32),
            faces=np.concatenate([p.faces + o for p, o in zip(parts, offsets, strict=True)]).astype(np.int32),
            face_colors=np.concatenate([p.face_colors for p in parts]).astype(np.uint8),
            face_kind=np.concatenate([p.face_kind for p in parts]).astype(np.uint8),
            face_instance=np.concatenate([p.face_instance for p in parts]).astype(np.int32),
        )
