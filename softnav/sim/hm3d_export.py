"""The embedded benchmark in HM3D's and HM3D-OVON's released forms, to test the real-data paths
without the licensed data.

A home becomes an HM3D scene directory (``hm3d/<split>/<NNNNN-name>/``) with ``name.glb`` (its
colours in a texture that the loader must sample), ``name.semantic.glb`` (one colour per instance,
also a texture) and ``name.semantic.txt``, its vertices rotated into a stage frame (by default
HM3D's: z up, y front) that ``hm3d/hm3d_annotated_basis.scene_dataset_config.json`` declares as
HM3D's does; its episodes become an OVON scene file with goal keys by
scene file name, string object ids, ids numbered from 0, view points with rotations and ious and
the generator's other fields. Read back through `episode_files` and `hm3d`, they must give the
same episodes, frames and navigability as the embedded path.
"""

from __future__ import annotations

import gzip
import json
from pathlib import Path
from typing import Any

import numpy as np

from softnav.geometry import stage_to_world
from softnav.sim.episode_files import content_path, parse_object_id, write_scene_episodes
from softnav.sim.hm3d import HABITAT_GLB_FRONT, HABITAT_GLB_UP, HEADER
from softnav.sim.homes import HomeSpec
from softnav.sim.mesh import build_mesh
from softnav.sim.scene_mesh import CEILING, FLOOR, WALL

_STRUCTURE_NAMES = {FLOOR: "floor", WALL: "wall", CEILING: "ceiling"}


def instance_color(instance_id: int) -> int:
    """A distinct 0xRRGGBB per instance id, spread over the colour cube (a bijection on 24 bits)."""
    return (instance_id * 0x9E3779) & 0xFFFFFF  # odd multiplier: invertible modulo 2**24


def _atlas(colors: np.ndarray) -> tuple[Any, np.ndarray]:
    """A texture with one texel per distinct colour, and each colour row's texel-centre (u, v)."""
    from PIL import Image

    palette, index = np.unique(colors, axis=0, return_inverse=True)
    side = max(1, int(np.ceil(np.sqrt(len(palette)))))
    image = np.zeros((side, side, 3), np.uint8)
    image[np.arange(len(palette)) // side, np.arange(len(palette)) % side] = palette
    texel = np.stack([np.arange(len(palette)) % side, np.arange(len(palette)) // side], axis=1) + 0.5
    uv = np.stack([texel[:, 0] / side, 1.0 - texel[:, 1] / side], axis=1)  # glTF's v points down the image
    return Image.fromarray(image), uv[index.reshape(-1)]


def _textured_glb(triangles: np.ndarray, face_colors: np.ndarray) -> bytes:
    import trimesh

    image, face_uv = _atlas(face_colors)
    mesh = trimesh.Trimesh(
        vertices=triangles.reshape(-1, 3),
        faces=np.arange(3 * len(triangles)).reshape(-1, 3),
        visual=trimesh.visual.TextureVisuals(
            uv=np.repeat(face_uv, 3, axis=0),
            material=trimesh.visual.material.PBRMaterial(baseColorTexture=image, baseColorFactor=[255, 255, 255, 255]),
        ),
        process=False,
    )
    return trimesh.Scene(mesh).export(file_type="glb")


DATASET_CONFIG = "hm3d_annotated_basis.scene_dataset_config.json"


def dataset_config(hm3d_split: str, up: tuple[float, ...], front: tuple[float, ...]) -> dict[str, Any]:
    """A scene dataset config in the form of HM3D's annotated one, declaring the stage frame."""
    return {
        "stages": {
            "paths": {".glb": [f"{hm3d_split}/*/*.basis.glb"]},
            "default_attributes": {
                "shader_type": "flat", "up": list(up), "front": list(front), "origin": [0, 0, 0],
                "semantic_descriptor_filename": "%%CONFIG_NAME_AS_ASSET_FILENAME%%.semantic.txt",
                "semantic_asset": "%%CONFIG_NAME_AS_ASSET_FILENAME%%.semantic.glb", "has_semantic_textures": True,
            },
        },
        "objects": {},
        "light_setups": {},
        "scene_instances": {
            "default_attributes": {"default_lighting": "no_lights"},
            "paths": {".json": [f"{hm3d_split}/*/*.basis.scene_instance.json"]},
        },
    }  # fmt: skip


def export_scene(
    spec: HomeSpec, folder: Path, name: str, up: tuple[float, ...] = HABITAT_GLB_UP,
    front: tuple[float, ...] = HABITAT_GLB_FRONT,
) -> None:  # fmt: skip
    """Write one home as HM3D's ``name.glb``, ``name.semantic.glb`` and ``name.semantic.txt``, its
    vertices in the stage frame `up`/`front` (the inverse of the loader's rotation)."""
    mesh = build_mesh(spec)
    to_stage = stage_to_world(up, front, "export frame").T
    triangles = (mesh.vertices[mesh.faces] @ to_stage.T).astype(np.float32)
    top = max([obj.instance_id for obj in spec.objects], default=0)
    structure_ids = {kind: top + 1 + i for i, kind in enumerate(_STRUCTURE_NAMES)}
    instance = mesh.face_instance.astype(np.int64).copy()
    for kind, instance_id in structure_ids.items():
        instance[(mesh.face_instance == 0) & (mesh.face_kind == kind)] = instance_id
    packed = np.vectorize(instance_color)(instance)
    semantic_colors = np.stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255], axis=1).astype(np.uint8)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{name}.glb").write_bytes(_textured_glb(triangles, mesh.face_colors))
    (folder / f"{name}.semantic.glb").write_bytes(_textured_glb(triangles, semantic_colors))
    lines = [HEADER]
    for obj in spec.objects:
        lines.append(f'{obj.instance_id},{instance_color(obj.instance_id):06X},"{obj.category}",{obj.room}')
    for kind, instance_id in structure_ids.items():
        lines.append(f'{instance_id},{instance_color(instance_id):06X},"{_STRUCTURE_NAMES[kind]}",-1')
    (folder / f"{name}.semantic.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")


def _released_goal(goal: dict[str, Any]) -> dict[str, Any]:
    category = goal["object_category"]
    semantic_id = parse_object_id(goal["object_id"])  # the benchmark's files before OVON's ids held ints
    views = [
        {"agent_state": {"position": v["agent_state"]["position"], "rotation": [0.0, 0.0, 0.0, 1.0]}, "iou": 0.0}
        for v in goal["view_points"]
    ]
    return {
        "object_category": category,
        "object_id": f"{category}_{semantic_id}",
        "object_name": f"{category}_{semantic_id}",
        "position": goal["position"],
        "view_points": views,
    }


def export_split(
    data_dir: Path, split: str, out: Path, hm3d_split: str = "val", up: tuple[float, ...] = HABITAT_GLB_UP,
    front: tuple[float, ...] = HABITAT_GLB_FRONT,
) -> dict[str, str]:  # fmt: skip
    """Export every home of a benchmark split and its episodes; returns embedded id -> exported id.

    Scenes go to ``out/scene_datasets/hm3d/<hm3d_split>/`` in the stage frame `up`/`front`, which
    ``out/scene_datasets/hm3d/hm3d_annotated_basis.scene_dataset_config.json`` declares; episodes to
    ``out/episodes/<split>/content/<name>.json.gz`` with ``<split>/<split>.json.gz`` beside them.
    """
    data_dir, out = Path(data_dir), Path(out)
    files = sorted((data_dir / split / "content").glob("*.json.gz"))
    if not files:
        raise FileNotFoundError(f"{data_dir / split / 'content'}: no episode files to export")
    renamed: dict[str, str] = {}
    for number, path in enumerate(files):
        with gzip.open(path, "rt", encoding="utf-8") as handle:
            data = json.load(handle)
        embedded_id = path.name[: -len(".json.gz")]
        name = embedded_id.replace("-", "")  # HM3D names have no dash; the directory adds the number
        folder = f"hm3d/{hm3d_split}/{number:05d}-{name}"
        export_scene(
            HomeSpec.from_json((data_dir / "homes" / f"{embedded_id}.json").read_text()),
            out / "scene_datasets" / folder,
            name,
            up,
            front,
        )
        scene_id = f"{folder}/{name}.basis.glb"
        goals = {
            f"{name}.basis.glb_{key[len(embedded_id) + 1 :]}": [_released_goal(g) for g in value]
            for key, value in data["goals_by_category"].items()
        }
        episodes = []
        for index, episode in enumerate(data["episodes"]):
            episodes.append(
                {
                    "episode_id": str(index),
                    "scene_id": scene_id,
                    "scene_dataset_config": "./data/scene_datasets/hm3d/hm3d_annotated_basis.scene_dataset_config.json",
                    "additional_obj_config_paths": [],
                    "start_position": episode["start_position"],
                    "start_rotation": episode["start_rotation"],
                    "info": {**episode["info"], "euclidean_distance": 0.0},
                    "goals": [],
                    "start_room": None,
                    "shortest_paths": None,
                    "object_category": episode["object_category"],
                    "children_object_categories": [],
                }
            )
            renamed[episode["episode_id"]] = f"{name}:{index}"
        write_scene_episodes(
            content_path(out / "episodes", split, name), episodes, goals,
            category_to_task_category_id={}, category_to_scene_annotation_category_id={},
        )  # fmt: skip
    write_scene_episodes(out / "episodes" / split / f"{split}.json.gz", [], {})
    config = json.dumps(dataset_config(hm3d_split, up, front), indent=2) + "\n"
    (out / "scene_datasets" / "hm3d" / DATASET_CONFIG).write_text(config, encoding="utf-8")
    return renamed
