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

The episodes' positions are in Habitat's world frame (y up), but a scan's glb holds its vertices
in the scan's own frame, which Habitat-Sim rotates into the world by the stage `up` and `front`
of the scene dataset config: HM3D's ``hm3d_annotated_basis.scene_dataset_config.json`` declares
``"up": [0, 0, 1], "front": [0, 1, 0]`` (z up, as Matterport captures), which is also
Habitat-Sim's default for any ``.glb`` stage ("assumes MP3D glb with gravity = -Z",
``StageAttributesManager::setDefaultAssetNameBasedAttributes``). So the loader reads the frame
from the ``*.scene_dataset_config.json`` files nearest the scene under the scenes directory
(`stage_frame`), takes Habitat-Sim's default where there are none, lets `sim.scan_up` /
`sim.scan_front` override both, and rotates both meshes with `geometry.stage_to_world`.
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
from softnav.geometry import stage_to_world
from softnav.sim.config import frame_problem
from softnav.sim.scene_mesh import CEILING, FLOOR, OBJECT, WALL, SceneMesh

HEADER = "HM3D Semantic Annotations"
DEFAULT_SCENE_PATH_PREFIX = "data/scene_datasets/"  # habitat-lab strips it before joining scenes_dir
# annotated categories that are the building, not objects: their faces take this kind and instance 0
STRUCTURE = {"floor": FLOOR, "ceiling": CEILING, "wall": WALL}
_UP = 0.9  # |normal_y| above which an unannotated face counts as floor (facing up) or ceiling (down)
DATASET_CONFIG_SUFFIX = ".scene_dataset_config.json"
# Habitat-Sim's frame for a .glb stage that no config orients (StageAttributesManager.cpp:
# "assumes MP3D glb with gravity = -Z"): z up, y front; HM3D's released configs declare the same
HABITAT_GLB_UP = (0.0, 0.0, 1.0)
HABITAT_GLB_FRONT = (0.0, 1.0, 0.0)


class SceneFileError(SoftNavError, ValueError):
    """A scene file (a generated home's JSON, an HM3D mesh or its annotation) is missing,
    unreadable, or in a form this loader cannot read."""


@dataclass(frozen=True)
class SemanticTable:
    """One scene's `.semantic.txt`: instance id -> category, and colour (0xRRGGBB) -> instance id."""

    categories: dict[int, str]
    color_to_id: dict[int, int]


@dataclass(frozen=True)
class StageFrame:
    """A scan's up and front directions in its files (the semantic mesh may differ, as Habitat's
    `semantic_up` / `semantic_front` allow), and where they were read (for messages)."""

    up: tuple[float, ...]
    front: tuple[float, ...]
    semantic_up: tuple[float, ...]
    semantic_front: tuple[float, ...]
    source: str

    @property
    def axes(self) -> tuple[tuple[float, ...], ...]:
        return (self.up, self.front, self.semantic_up, self.semantic_front)

    def render_to_world(self) -> np.ndarray:
        return stage_to_world(self.up, self.front, self.source)

    def semantic_to_world(self) -> np.ndarray:
        return stage_to_world(self.semantic_up, self.semantic_front, self.source)


HABITAT_DEFAULT_FRAME = StageFrame(
    HABITAT_GLB_UP, HABITAT_GLB_FRONT, HABITAT_GLB_UP, HABITAT_GLB_FRONT, "Habitat-Sim's default for a .glb stage"
)


@dataclass(frozen=True)
class ScenePaths:
    render: Path
    semantic_glb: Path
    semantic_txt: Path
    frame: StageFrame = HABITAT_DEFAULT_FRAME


def _vector(attributes: dict[str, Any], key: str, default: tuple[float, ...], where: str) -> tuple[float, ...]:
    value = attributes.get(key, default)
    if (
        not isinstance(value, (list, tuple))
        or len(value) != 3
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
    ):
        raise SceneFileError(f"{where}.{key}: expected 3 numbers, got {value!r}")
    return tuple(float(v) for v in value)


def read_dataset_frame(path: Path) -> StageFrame:
    """The stage frame a Habitat scene dataset config declares for its stages
    (``stages.default_attributes``: `up`, `front`, `semantic_up`, `semantic_front`, `origin`);
    keys it leaves out take Habitat-Sim's .glb default, the semantic ones the render mesh's."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise SceneFileError(f"{path}: not a readable scene dataset config ({err})") from None
    stages = data.get("stages", {}) if isinstance(data, dict) else None
    attributes = stages.get("default_attributes", {}) if isinstance(stages, dict) else None
    if not isinstance(attributes, dict):
        raise SceneFileError(f"{path}: expected a JSON object with stages.default_attributes a mapping")
    where = f"{path}: stages.default_attributes"
    if ("up" in attributes) != ("front" in attributes):
        raise SceneFileError(f"{where}: declares only one of 'up' and 'front'; expected both or neither")
    up = _vector(attributes, "up", HABITAT_GLB_UP, where)
    front = _vector(attributes, "front", HABITAT_GLB_FRONT, where)
    if ("semantic_up" in attributes) != ("semantic_front" in attributes):
        raise SceneFileError(f"{where}: declares only one of 'semantic_up' and 'semantic_front'")
    frame = StageFrame(
        up, front, _vector(attributes, "semantic_up", up, where), _vector(attributes, "semantic_front", front, where),
        str(path),
    )  # fmt: skip
    origin = _vector(attributes, "origin", (0.0, 0.0, 0.0), where)
    if any(origin):
        raise SceneFileError(f"{where}.origin: {list(origin)}; only [0, 0, 0] (HM3D's) is supported")
    for problem in (frame_problem(up, front), frame_problem(frame.semantic_up, frame.semantic_front)):
        if problem:
            raise SceneFileError(f"{where}: {problem}")
    return frame


def dataset_configs(scenes_dir: Path, scene_file: Path) -> list[Path]:
    """The scene dataset configs nearest a scene: those in the first folder that has any, from the
    scene's own folder up to `scenes_dir` (HM3D: ``<scenes-dir>/hm3d/*.scene_dataset_config.json``)."""
    root, folder = Path(scenes_dir).resolve(), Path(scene_file).resolve().parent
    while True:
        found = sorted(folder.glob(f"*{DATASET_CONFIG_SUFFIX}"))
        if found or folder == root or root not in folder.parents:
            return found
        folder = folder.parent


def stage_frame(
    scenes_dir: Path, scene_file: Path, up: tuple[float, ...] = (), front: tuple[float, ...] = ()
) -> StageFrame:
    """The frame a scan's files are in: `up`/`front` when given (sim.scan_up / sim.scan_front),
    else what its scene dataset configs declare (they must agree), else Habitat-Sim's default."""
    if up or front:
        return StageFrame(tuple(up), tuple(front), tuple(up), tuple(front), "sim.scan_up / sim.scan_front")
    configs = dataset_configs(scenes_dir, scene_file)
    if not configs:
        return HABITAT_DEFAULT_FRAME
    frames = [read_dataset_frame(path) for path in configs]
    for other in frames[1:]:
        if other.axes != frames[0].axes:
            raise SceneFileError(
                f"{other.source} declares the stage frame up {list(other.up)} front {list(other.front)} but"
                f" {frames[0].source} declares up {list(frames[0].up)} front {list(frames[0].front)}; keep one, or"
                " set sim.scan_up and sim.scan_front"
            )
    return frames[0]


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


def resolve_scene(
    scenes_dir: Path, scene_id: str, up: tuple[float, ...] = (), front: tuple[float, ...] = ()
) -> ScenePaths:
    """The files of the scene an episode's `scene_id` names under `scenes_dir`, preferring the
    plain-glb release (``name.glb``) to the Basis one it names (``name.basis.glb``), and the
    frame they are in (`stage_frame`)."""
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
    semantic_glb, semantic_txt = folder / f"{name}.semantic.glb", folder / f"{name}.semantic.txt"
    for path in (semantic_glb, semantic_txt):
        if not path.is_file():
            raise SceneFileError(f"scene '{scene_id}': {path} is missing (the HM3D-Semantics annotation)")
    return ScenePaths(render, semantic_glb, semantic_txt, stage_frame(Path(scenes_dir), named, up, front))


def check_scenes(
    scene_ids: list[str], scenes_dir: str, up: tuple[float, ...] = (), front: tuple[float, ...] = ()
) -> None:
    """Before any episode runs: every scanned scene the episodes name exists under `scenes_dir`
    with its annotation, in a form trimesh can decode, in a frame its configs declare clearly (a
    one-line error otherwise)."""
    if scene_ids and not scenes_dir:
        raise SceneFileError(
            f"scene '{scene_ids[0]}' is a scene file: pass --scenes-dir DIR (or sim.scenes_dir) naming the"
            " directory its path is relative to"
        )
    for scene_id in sorted(set(scene_ids)):
        _check_decodable(resolve_scene(Path(scenes_dir), scene_id, up, front).render)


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


def load_triangles(path: Path, exact_colors: bool, to_world: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(F, 3, 3) float32 triangles of every mesh node of a glb, rotated by `to_world` (3x3: the
    file's stage frame into the world frame), and (F, 3) uint8 face colours."""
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
        if to_world is not None:
            vertices = vertices @ to_world.T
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
    render, albedo = load_triangles(paths.render, exact_colors=False, to_world=paths.frame.render_to_world())
    semantic, instance_colors = load_triangles(
        paths.semantic_glb, exact_colors=True, to_world=paths.frame.semantic_to_world()
    )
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
