"""HM3D scenes on the CPU: a scanned home's `.glb`, `.semantic.glb` and `.semantic.txt` as a SceneMesh.

An HM3D scene directory (``<scenes_dir>/hm3d/<split>/<NNNNN-name>/``) holds the mesh (``name.glb``
in the plain-glb release, ``name.basis.glb`` in the Habitat release), the instance annotation
``name.semantic.glb`` whose surface colours are instance colours, and ``name.semantic.txt``, one
line ``id,RRGGBB,"category",region`` per instance under the header ``HM3D Semantic Annotations``.
Loading them with trimesh gives what the generated homes give the renderer and the navigability
grid: per-face albedo (sampled from the texture at the face's centroid, or the vertex colours),
per-face instance id (the semantic mesh's colour at the same place, looked up in the txt file)
and per-face kind (the annotated floor, ceiling and wall; everything else annotated is an object).
Structure keeps instance id 0, as in the generated homes, so the object bank sees only objects.

The Habitat release compresses its textures with Basis Universal (KTX2), which trimesh cannot
decode; such a file is refused with a message that says to put the plain-glb release beside it.
The glb's frame (y up, as glTF defines it) is taken as Habitat's world frame, in which the
episodes' positions are given.
"""

from __future__ import annotations

import csv
import json
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from softnav.errors import SoftNavError
from softnav.sim.scene_mesh import CEILING, FLOOR, OBJECT, WALL, SceneMesh

HEADER = "HM3D Semantic Annotations"
DEFAULT_SCENE_PATH_PREFIX = "data/scene_datasets/"  # habitat-lab strips it before joining scenes_dir
# annotated categories that are the building, not objects: their faces take this kind and instance 0
STRUCTURE = {"floor": FLOOR, "ceiling": CEILING, "wall": WALL}
_UP = 0.9  # |normal_y| above which an unannotated face counts as floor (facing up) or ceiling (down)


class SceneFileError(SoftNavError, ValueError):
    """A scene file (a generated home's JSON, an HM3D mesh or its annotation) is missing,
    unreadable, or in a form this loader cannot read."""


@dataclass(frozen=True)
class SemanticTable:
    """One scene's `.semantic.txt`: instance id -> category, and colour (0xRRGGBB) -> instance id."""

    categories: dict[int, str]
    color_to_id: dict[int, int]


@dataclass(frozen=True)
class ScenePaths:
    render: Path
    semantic_glb: Path
    semantic_txt: Path


def read_semantic_txt(path: Path) -> SemanticTable:
    """Parse HM3D's instance table; a bad line is an error naming the file and the line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise SceneFileError(f"{path}: no such semantic annotation file") from None
    lines = text.splitlines()
    if not lines or lines[0].strip() != HEADER:
        raise SceneFileError(f"{path}: line 1 is not the header {HEADER!r}; not an HM3D semantic.txt")
    categories: dict[int, str] = {}
    color_to_id: dict[int, int] = {}
    for number, fields in enumerate(csv.reader(lines[1:]), start=2):
        if not fields or not "".join(fields).strip():
            continue
        where = f"{path} line {number}"
        if len(fields) != 4:
            raise SceneFileError(f'{where}: expected 4 fields (id,RRGGBB,"category",region), got {len(fields)}')
        try:
            instance, color = int(fields[0]), int(fields[1].strip().removeprefix("0x").removeprefix("#"), 16)
        except ValueError:
            raise SceneFileError(f"{where}: id {fields[0]!r} or colour {fields[1]!r} is not a number") from None
        if instance < 1 or instance in categories:
            raise SceneFileError(f"{where}: instance id {instance} is below 1 or repeated")
        if color in color_to_id:
            raise SceneFileError(f"{where}: colour {fields[1]} already names instance {color_to_id[color]}")
        categories[instance] = fields[2].strip()
        color_to_id[color] = instance
    return SemanticTable(categories, color_to_id)


def resolve_scene(scenes_dir: Path, scene_id: str) -> ScenePaths:
    """The files of the scene an episode's `scene_id` names under `scenes_dir`, preferring the
    plain-glb release (``name.glb``) to the Basis one it names (``name.basis.glb``)."""
    relative = scene_id.removeprefix(DEFAULT_SCENE_PATH_PREFIX)
    named = Path(scenes_dir) / relative
    name = named.name.split(".")[0]
    folder = named.parent
    plain = folder / f"{name}.glb"
    render = plain if plain.is_file() else named
    if not render.is_file():
        raise SceneFileError(
            f"scene '{scene_id}': neither {plain} nor {named} exists; expected HM3D's layout under the scenes"
            " directory (<scenes-dir>/hm3d/<split>/<NNNNN-name>/<name>.glb)"
        )
    paths = ScenePaths(render, folder / f"{name}.semantic.glb", folder / f"{name}.semantic.txt")
    for path in (paths.semantic_glb, paths.semantic_txt):
        if not path.is_file():
            raise SceneFileError(f"scene '{scene_id}': {path} is missing (the HM3D-Semantics annotation)")
    return paths


def check_scenes(scene_ids: list[str], scenes_dir: str) -> None:
    """Before any episode runs: every scanned scene the episodes name exists under `scenes_dir`
    with its annotation, in a form trimesh can decode (a one-line error otherwise)."""
    if scene_ids and not scenes_dir:
        raise SceneFileError(
            f"scene '{scene_ids[0]}' is a scene file: pass --scenes-dir DIR (or sim.scenes_dir) naming the"
            " directory its path is relative to"
        )
    for scene_id in sorted(set(scene_ids)):
        _check_decodable(resolve_scene(Path(scenes_dir), scene_id).render)


def glb_json(path: Path) -> dict[str, Any]:
    """The JSON chunk of a binary glTF file."""
    with open(path, "rb") as handle:
        head = handle.read(20)
        if len(head) < 20 or head[:4] != b"glTF":
            raise SceneFileError(f"{path}: not a binary glTF (.glb) file")
        length, kind = struct.unpack("<I4s", head[12:20])
        if kind != b"JSON":
            raise SceneFileError(f"{path}: the first glb chunk is {kind!r}, expected JSON")
        try:
            return json.loads(handle.read(length))
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise SceneFileError(f"{path}: the glb's JSON chunk is not valid JSON ({err})") from None


def uses_basis_textures(gltf: dict[str, Any]) -> bool:
    extensions = set(gltf.get("extensionsUsed", [])) | set(gltf.get("extensionsRequired", []))
    images = gltf.get("images", [])
    return "KHR_texture_basisu" in extensions or any(
        image.get("mimeType") == "image/ktx2" or str(image.get("uri", "")).endswith((".ktx2", ".basis"))
        for image in images
    )


def _check_decodable(path: Path) -> None:
    if uses_basis_textures(glb_json(path)):
        stem = path.name.split(".")[0]
        raise SceneFileError(
            f"{path}: its textures are Basis Universal (KTX2), which trimesh cannot decode; download HM3D's"
            f" plain-glb release (hm3d-<split>-glb-v0.2) and put {stem}.glb beside it"
        )


def _texture_image(material: Any) -> np.ndarray | None:
    image = getattr(material, "baseColorTexture", None) or getattr(material, "image", None)
    return None if image is None else np.asarray(image.convert("RGB"), dtype=np.uint8)


def _base_factor(material: Any) -> np.ndarray:
    factor = getattr(material, "baseColorFactor", None)
    if factor is None:
        return np.ones(3)
    factor = np.asarray(factor)[:3]  # trimesh keeps glTF's [0, 1] factor as uint8 0-255
    return factor / 255.0 if np.issubdtype(factor.dtype, np.integer) else factor.astype(np.float64)


def _sample(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Nearest texel of `image` at each (u, v), glTF's v pointing down the image, wrapping."""
    h, w = image.shape[:2]
    u, v = np.mod(uv[:, 0], 1.0), np.mod(uv[:, 1], 1.0)
    cols = np.clip(np.floor(u * w).astype(np.int64), 0, w - 1)
    rows = np.clip(np.floor((1.0 - v) * h).astype(np.int64), 0, h - 1)
    return image[rows, cols]


def _face_colors(mesh: Any, exact: bool) -> np.ndarray:
    """(F, 3) uint8 colour of each face: the texture at the face's centroid, else vertex or face
    colours (`exact`: the first corner's colour, as an instance colour must not be blended)."""
    visual = mesh.visual
    faces = np.asarray(mesh.faces)
    kind = getattr(visual, "kind", None)
    if kind == "texture" and getattr(visual, "uv", None) is not None:
        image = _texture_image(visual.material)
        if image is not None:
            uv = np.asarray(visual.uv, dtype=np.float64)[faces].mean(axis=1)
            colors = _sample(image, uv).astype(np.float64)
            if not exact:
                colors = colors * _base_factor(visual.material)
            return np.clip(np.rint(colors), 0, 255).astype(np.uint8)
    if kind == "vertex":
        rgb = np.asarray(visual.vertex_colors)[:, :3][faces]
        return rgb[:, 0].astype(np.uint8) if exact else np.rint(rgb.mean(axis=1)).astype(np.uint8)
    if kind == "face":
        return np.asarray(visual.face_colors)[:, :3].astype(np.uint8)
    material = getattr(visual, "material", None)
    main = getattr(material, "main_color", None)
    color = np.asarray(main[:3] if main is not None else (128, 128, 128), dtype=np.uint8)
    return np.tile(color, (len(faces), 1))


def load_triangles(path: Path, exact_colors: bool) -> tuple[np.ndarray, np.ndarray]:
    """(F, 3, 3) float32 world triangles of every mesh node of a glb, and (F, 3) uint8 face colours."""
    import trimesh

    path = Path(path)
    _check_decodable(path)
    try:
        scene = trimesh.load(str(path), force="scene", process=False)
    except Exception as err:  # trimesh raises many types for a damaged file
        raise SceneFileError(f"{path}: trimesh could not read it ({type(err).__name__}: {err})") from None
    triangles, colors = [], []
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        mesh = scene.geometry[name]
        if not hasattr(mesh, "faces") or len(mesh.faces) == 0:
            continue
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        vertices = vertices @ transform[:3, :3].T + transform[:3, 3]
        triangles.append(vertices[np.asarray(mesh.faces)].astype(np.float32))
        colors.append(_face_colors(mesh, exact_colors))
    if not triangles:
        raise SceneFileError(f"{path}: the glb holds no triangles")
    return np.concatenate(triangles), np.concatenate(colors)


def _instances_of(render: np.ndarray, semantic: np.ndarray, semantic_ids: np.ndarray) -> np.ndarray:
    """Instance id of each render face: the semantic face at the same place (the same face when
    both meshes list the same triangles, as an export does; else the nearest centroid)."""
    if render.shape == semantic.shape and np.allclose(render, semantic, atol=1e-5):
        return semantic_ids
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(semantic.mean(axis=1)).query(render.mean(axis=1))
    return semantic_ids[nearest]


def load_scan_mesh(paths: ScenePaths) -> tuple[SceneMesh, dict[int, str]]:
    """The scene as a SceneMesh, and the category of every object instance it contains."""
    table = read_semantic_txt(paths.semantic_txt)
    render, albedo = load_triangles(paths.render, exact_colors=False)
    semantic, instance_colors = load_triangles(paths.semantic_glb, exact_colors=True)
    packed = (instance_colors[:, 0].astype(np.int64) << 16) | (instance_colors[:, 1].astype(np.int64) << 8)
    packed |= instance_colors[:, 2].astype(np.int64)
    colors, inverse = np.unique(packed, return_inverse=True)
    semantic_ids = np.asarray([table.color_to_id.get(int(c), 0) for c in colors], dtype=np.int32)[inverse.ravel()]
    instance = _instances_of(render, semantic, semantic_ids)
    normals = np.cross(render[:, 1] - render[:, 0], render[:, 2] - render[:, 0]).astype(np.float64)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    kind = np.full(len(render), WALL, dtype=np.uint8)
    kind[normals[:, 1] >= _UP] = FLOOR  # unannotated surfaces: by orientation
    kind[normals[:, 1] <= -_UP] = CEILING
    annotated = instance > 0
    structure = {i: STRUCTURE[c.lower()] for i, c in table.categories.items() if c.lower() in STRUCTURE}
    is_structure = np.isin(instance, list(structure)) if structure else np.zeros(len(instance), bool)
    for instance_id, structure_kind in structure.items():
        kind[instance == instance_id] = structure_kind
    kind[annotated & ~is_structure] = OBJECT
    instance = np.where(is_structure, 0, instance).astype(np.int32)
    mesh = SceneMesh(
        vertices=render.reshape(-1, 3),
        faces=np.arange(3 * len(render), dtype=np.int32).reshape(-1, 3),
        face_colors=albedo,
        face_kind=kind,
        face_instance=instance,
    )
    present = set(np.unique(instance).tolist()) - {0}
    return mesh, {i: c for i, c in table.categories.items() if i in present}
