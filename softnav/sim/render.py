"""CPU ray-cast renderer: RGB, planar depth and instance ids from one Embree query per pixel.

Embree (through embreex) was measured against Open3D's RaycastingScene on this machine: both
trace about 4.6 M rays/s per core, so the declared dependency (embreex) is used and the pixel
rows are split over a few threads (embreex releases the GIL while tracing). Rays are cast with
un-normalised camera directions whose optical-axis component is -1, so the hit distance Embree
returns *is* the planar depth Habitat reports; no per-pixel division is needed.
"""

from __future__ import annotations

import itertools
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from softnav.geometry import Intrinsics
from softnav.sim.scene_mesh import SceneMesh


@dataclass(frozen=True)
class Lighting:
    """A directional key light plus ambient, dimmed mildly with distance so depth reads in RGB."""

    direction: tuple[float, float, float] = (0.35, 1.0, 0.55)  # towards the light, world frame
    ambient: float = 0.45
    diffuse: float = 0.55
    falloff: float = 0.06  # brightness *= 1 / (1 + falloff * distance in metres)


@dataclass
class _RayCache:
    """Camera-frame ray directions for one intrinsics, flattened to (N, 3) float32."""

    directions: np.ndarray  # (N, 3), z = -1
    lengths: np.ndarray  # (N,) |direction|, turns planar depth into range for the falloff


def validate_mesh(mesh: SceneMesh) -> None:
    if not isinstance(mesh, SceneMesh):
        raise TypeError(f"Renderer expects a SceneMesh, got {type(mesh).__name__}")
    if len(mesh.faces) == 0:
        raise ValueError("Renderer needs a SceneMesh with at least one face; got an empty mesh")
    if mesh.vertices.ndim != 2 or mesh.vertices.shape[1] != 3:
        raise ValueError(f"SceneMesh.vertices must be (V, 3), got {mesh.vertices.shape}")
    if mesh.faces.min() < 0 or mesh.faces.max() >= len(mesh.vertices):
        raise ValueError(f"SceneMesh.faces index vertices outside [0, {len(mesh.vertices)})")


_EYE3 = np.eye(3)


def validate_request(
    camera_to_world: np.ndarray,
    intrinsics: Intrinsics,
    rgb: bool,
    depth: bool,
    semantic: bool,
    min_depth: float,
    max_depth: float,
) -> np.ndarray:
    """The checks every renderer's `render` makes of its arguments; returns the pose as float64."""
    if not isinstance(intrinsics, Intrinsics):
        raise TypeError(f"intrinsics must be a geometry.Intrinsics, got {type(intrinsics).__name__}")
    if not (0.0 <= min_depth < max_depth):
        raise ValueError(f"need 0 <= min_depth < max_depth, got min_depth={min_depth}, max_depth={max_depth}")
    if not (rgb or depth or semantic):
        raise ValueError("render() was asked for nothing: set at least one of rgb, depth, semantic")
    return validate_pose(camera_to_world)


def validate_pose(camera_to_world: np.ndarray) -> np.ndarray:
    matrix = np.asarray(camera_to_world, dtype=np.float64)
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        raise ValueError(f"camera_to_world must be a finite 4x4 matrix, got shape {matrix.shape}")
    rotation = matrix[:3, :3]
    if float(np.abs(rotation @ rotation.T - _EYE3).max()) > 1e-4:  # not np.allclose: 10x its cost per frame
        raise ValueError("camera_to_world's upper-left 3x3 block is not a rotation (R @ R.T != I)")
    return matrix


def _rotate(vectors: np.ndarray, rotation_t: np.ndarray) -> np.ndarray:
    """vectors @ rotation_t without BLAS: OpenBLAS worker threads spin after a call and would
    steal the cores the ray-casting threads need (measured: ~2x CPU time per frame)."""
    out = vectors[:, :1] * rotation_t[0]
    out += vectors[:, 1:2] * rotation_t[1]
    out += vectors[:, 2:3] * rotation_t[2]
    return out


class Renderer:
    """Renders a SceneMesh from any camera pose. Build once per scene; `render` is thread-safe."""

    def __init__(self, mesh: SceneMesh, lighting: Lighting | None = None, threads: int | None = None) -> None:
        validate_mesh(mesh)
        self.mesh = mesh
        self.lighting = lighting or Lighting()
        self.threads = max(1, int(threads if threads is not None else min(os.cpu_count() or 1, 4)))
        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(
            self._scene, np.ascontiguousarray(mesh.vertices, np.float32), np.ascontiguousarray(mesh.faces, np.int32)
        )
        light = np.asarray(self.lighting.direction, dtype=np.float64)
        self._albedo = mesh.face_colors.astype(np.float32) / 255.0
        self._normals, self._plane_offsets = self._face_planes(mesh)
        self._lambert = self._normals @ (light / np.linalg.norm(light))
        # one trailing row for "no hit" (primID -1): instance 0
        self._instance = np.append(np.asarray(mesh.face_instance, np.int32), np.int32(0))
        self._rays: dict[Intrinsics, _RayCache] = {}
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None

    @staticmethod
    def _face_planes(mesh: SceneMesh) -> tuple[np.ndarray, np.ndarray]:
        """Unit face normals (F, 3) and plane offsets n . v0 (F,), float64."""
        tri = mesh.vertices[mesh.faces].astype(np.float64)
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        return normals, np.einsum("ij,ij->i", normals, tri[:, 0])

    def _ray_cache(self, intrinsics: Intrinsics) -> _RayCache:
        cache = self._rays.get(intrinsics)
        if cache is None:
            directions = np.ascontiguousarray(intrinsics.ray_directions().reshape(-1, 3), dtype=np.float32)
            cache = _RayCache(directions, np.linalg.norm(directions, axis=1).astype(np.float32))
            self._rays[intrinsics] = cache
        return cache

    def render(
        self,
        camera_to_world: np.ndarray,
        intrinsics: Intrinsics,
        rgb: bool = True,
        depth: bool = True,
        semantic: bool = True,
        min_depth: float = 0.0,
        max_depth: float = 10.0,
    ) -> dict[str, np.ndarray]:
        """Habitat-keyed observations: `rgb` (H,W,3) uint8, `depth` (H,W,1) float32, `semantic` (H,W) int32.

        Depth is planar (along the optical axis), clipped to [min_depth, max_depth], and max_depth
        where no surface is hit. Semantic is the face's instance id, 0 for structure and misses.
        """
        matrix = validate_request(camera_to_world, intrinsics, rgb, depth, semantic, min_depth, max_depth)
        cache = self._ray_cache(intrinsics)
        h, w = intrinsics.height, intrinsics.width
        out: dict[str, np.ndarray] = {}
        if rgb:
            out["rgb"] = np.empty((h * w, 3), np.uint8)
        if depth:
            out["depth"] = np.empty((h * w, 1), np.float32)
        if semantic:
            out["semantic"] = np.empty(h * w, np.int32)
        rotation = matrix[:3, :3].T.astype(np.float32)
        origin = matrix[:3, 3].astype(np.float32)
        bounds = np.linspace(0, h, min(self.threads, h) + 1).astype(int) * w
        chunks = [slice(int(a), int(b)) for a, b in itertools.pairwise(bounds) if b > a]

        shade = self._face_shade(matrix[:3, 3]) if rgb else None

        def work(rows: slice) -> None:
            self._trace(rows, cache, rotation, origin, shade, out, min_depth, max_depth)

        if self._pool is None or len(chunks) == 1:
            for rows in chunks:
                work(rows)
        else:
            for future in [self._pool.submit(work, rows) for rows in chunks]:
                future.result()
        if rgb:
            out["rgb"] = out["rgb"].reshape(h, w, 3)
        if depth:
            out["depth"] = out["depth"].reshape(h, w, 1)
        if semantic:
            out["semantic"] = out["semantic"].reshape(h, w)
        return out

    def _trace(
        self,
        rows: slice,
        cache: _RayCache,
        rotation: np.ndarray,
        origin: np.ndarray,
        shade: np.ndarray | None,
        out: dict[str, np.ndarray],
        min_depth: float,
        max_depth: float,
    ) -> None:
        """Cast one block of pixels and fill the requested outputs for it in place.

        A miss has primID -1, which indexes the per-face tables' trailing "nothing" row, and a
        hit distance of 1e37, which the depth clip turns into max_depth and the falloff into black.
        """
        directions = _rotate(cache.directions[rows], rotation)
        origins = np.empty_like(directions)
        origins[:] = origin
        need_t = "depth" in out or "rgb" in out
        hits = self._scene.run(origins, directions, output=1 if need_t else 0)
        face = hits["primID"] if need_t else hits
        if "semantic" in out:
            out["semantic"][rows] = np.take(self._instance, face)
        if not need_t:
            return
        t = hits["tfar"]
        if "depth" in out:
            np.clip(t, min_depth, max_depth, out=out["depth"][rows, 0])
        if shade is not None:
            falloff = t * cache.lengths[rows]
            falloff *= self.lighting.falloff
            falloff += 1.0
            np.reciprocal(falloff, out=falloff)
            colour = np.take(shade, face, axis=0)  # np.take: ~4x faster than fancy indexing here
            np.multiply(colour, falloff[:, None], out=colour)
            out["rgb"][rows] = colour

    def _face_shade(self, origin: np.ndarray) -> np.ndarray:
        """(F + 1, 3) float32 colour x 255 of every face as seen from `origin`, before distance falloff.

        Two-sided Lambert: every ray leaves the same origin, so which side of a face a ray sees is
        which side of the face's plane the camera is on; one test per face, not per pixel.
        """
        light = self.lighting
        front = np.einsum("ij,j->i", self._normals, origin) >= self._plane_offsets
        lambert = np.where(front, self._lambert, -self._lambert)
        brightness = light.ambient + light.diffuse * np.maximum(lambert, 0.0)
        shade = np.zeros((len(brightness) + 1, 3), np.float32)
        shade[:-1] = self._albedo * (255.0 * brightness[:, None]) + 0.5
        return shade

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Instance id (0 for structure or nothing) of the first surface each ray hits.

        Used for visibility tests (is an object seen from a view point?), not for frames.
        """
        origins = np.ascontiguousarray(np.broadcast_to(origins, np.shape(directions)), dtype=np.float32)
        directions = np.ascontiguousarray(directions, dtype=np.float32)
        if directions.ndim != 2 or directions.shape[1] != 3:
            raise ValueError(f"directions must be (N, 3), got {directions.shape}")
        face = self._scene.run(origins, directions)
        return np.take(self._instance, face)

    def close(self) -> None:
        """Stop the worker threads (also done when the renderer is garbage-collected)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __del__(self) -> None:
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=False)
