"""GOAT-Bench- and SG3D-style episodes on the embedded benchmark's homes, in the released formats.

Both tasks reuse the OVON benchmark's homes and its split rules (`docs/architecture.md` §6): a
task split is made of one OVON split's homes and takes its goals from that split's goal names,
so synonym and unseen names never appear in training homes and distractors are never goals.

- **GOAT** (`<data>/goat/<split>/content/<scene>.json.gz`, splits `train`, `val_seen`,
  `val_seen_synonyms`, `val_unseen`): `goals` keyed ``<scene>_<category>``, every instance with
  `object_id`, `object_category`, `position`, `view_points`, `children_object_categories`,
  `lang_desc` (`sim.descriptions`; null when no unambiguous description exists) and `image_goals`
  (`sim.image_goals`); `episodes` with 5-10 `tasks` ``[category, "object", null]``,
  ``[category, "description", object_id]`` or ``[category, "image", object_id, image_index]``.
- **SG3D**, navigation form as MTU3D runs it (`<data>/sg3d/<split>/content/...`, splits `train`
  from the train homes and `val` from the val_seen homes): the same `goals`, and `episodes` whose
  `tasks` are the steps of one activity, ``[category, "description", object_id, sentence]``.

An episode starts where the first sub-task's view points are `dataset.min_geodesic` to
`dataset.max_geodesic` away; every sub-task's view points are reachable from it, and consecutive
sub-tasks never name the same instance. Each task's directory has its own `MANIFEST.json`
(generator version, the configuration it was made from); generation is per home and skips homes
whose file exists, so a killed run resumes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

from softnav._configbase import to_dict
from softnav.errors import SoftNavError
from softnav.sim.config import MultiGoalConfig, SimConfig
from softnav.sim.descriptions import Description, describe_home
from softnav.sim.env import LoadedScene, build_scene
from softnav.sim.episode_files import content_path, write_task_episodes
from softnav.sim.episodes import object_view_points
from softnav.sim.homes import HomeSpec
from softnav.sim.image_goals import image_goal_record, sample_image_goals
from softnav.sim.vocabulary import goal_categories
from softnav.types import Pose

if TYPE_CHECKING:
    from softnav.config import Config

GENERATOR_VERSION = 1
# Each task split: the OVON split whose homes (and goal names) it uses.
HOME_SPLITS = {
    "goat": {
        "train": "train",
        "val_seen": "val_seen",
        "val_seen_synonyms": "val_seen_synonyms",
        "val_unseen": "val_unseen",
    },
    "sg3d": {"train": "train", "val": "val_seen"},
}
TASKS = tuple(HOME_SPLITS)
_FIRST = ("Go to", "Find", "Walk to")
_THEN = ("Then go to", "Next, find", "After that, walk to", "Then find")


class TaskBenchmarkError(SoftNavError, RuntimeError):
    """A task's episode directory was made from another configuration, or its homes are missing."""


def task_root(data_dir: Path, task: str) -> Path:
    if task not in HOME_SPLITS:
        raise ValueError(f"unknown task '{task}': expected one of {', '.join(TASKS)}")
    return Path(data_dir) / task


def _identity(cfg: Config, task: str) -> dict[str, Any]:
    sim: SimConfig = cfg.sim
    return {
        "generator_version": GENERATOR_VERSION,
        "task": task,
        "seed": cfg.seed,
        "multigoal": _task_settings(cfg.multigoal, task),
        "dataset": {k: getattr(cfg.dataset, k) for k in ("min_geodesic", "max_geodesic", "view_point_radius")},
        "sim": {k: getattr(sim, k) for k in ("camera_height", "hfov_deg", "max_tilt_deg")},
    }


_OTHER_TASK = {"goat": ("sg3d_",), "sg3d": ("goat_", "image_", "min_frame", "min_object")}


def _task_settings(mg: MultiGoalConfig, task: str) -> dict[str, Any]:
    """The settings a task's episodes depend on (another task's never invalidate them)."""
    return {k: v for k, v in to_dict(mg).items() if not k.startswith(_OTHER_TASK[task])}


def _seed(seed: int, task: str, scene_id: str) -> int:
    digest = hashlib.sha256(f"{seed}:{task}:{scene_id}".encode()).digest()
    return int.from_bytes(digest[:4], "little")


def ensure_task_benchmark(data_dir: Path, cfg: Config, task: str, progress: bool = True) -> Path:
    """Generate whatever part of a task's episodes is missing, on the benchmark's homes (which must
    exist: `sim.benchmark.ensure_benchmark`); returns the task's directory."""
    from softnav.sim.benchmark import load_home, open_manifest, scene_ids

    root = task_root(data_dir, task)
    manifest = root / "MANIFEST.json"
    identity = _identity(cfg, task)
    mismatch = (
        f"{root} holds {task} episodes made from another configuration (see {manifest}); pass another"
        " --data-dir or move that directory aside"
    )
    if open_manifest(manifest, identity, mismatch, TaskBenchmarkError):
        return root
    caster = dataclasses.replace(cfg.sim, renderer="embree")  # coverage is measured on instance ids alone
    jobs = [
        (split, home_split, scene)
        for split, home_split in HOME_SPLITS[task].items()
        for scene in scene_ids(cfg, home_split)
    ]
    for split, home_split, scene_id in tqdm(
        jobs, desc=f"generating {task} episodes", unit="home", disable=not progress
    ):
        out = content_path(root, split, scene_id)
        if out.exists():
            continue
        try:
            spec = load_home(Path(data_dir), scene_id)
        except FileNotFoundError as err:
            raise TaskBenchmarkError(f"{err}; generate the benchmark first (`softnav generate`)") from None
        scene = build_scene(spec, caster)
        rng = np.random.default_rng(_seed(cfg.seed, task, scene_id))
        goals, instances = scene_goals(scene, goal_categories(home_split), cfg, rng, images=task == "goat")
        if task == "goat":
            episodes = goat_episodes(scene, instances, cfg, rng)
        else:
            episodes = sg3d_episodes(scene, instances, cfg, rng)
        write_task_episodes(out, episodes, goals)
    manifest.write_text(json.dumps({"identity": identity, "complete": True}, indent=2, sort_keys=True))
    return root


@dataclasses.dataclass
class _Instance:
    """One goal instance of a home while its episodes are made."""

    record: dict[str, Any]  # as the file writes it
    views: np.ndarray  # (V, 3) view points
    description: Description | None


def scene_goals(
    scene: LoadedScene, categories: list[str], cfg: Config, rng: np.random.Generator, images: bool
) -> tuple[dict[str, list[dict[str, Any]]], dict[int, _Instance]]:
    """The `goals` of one home (every instance of its goal categories with view points), and the
    instances by id."""
    spec: HomeSpec = scene.spec  # type: ignore[assignment]
    mg: MultiGoalConfig = cfg.multigoal
    described = describe_home(spec, mg.near)
    wanted = set(categories)
    goals: dict[str, list[dict[str, Any]]] = {}
    instances: dict[int, _Instance] = {}
    for obj in spec.objects:
        if obj.category not in wanted:
            continue
        lo, hi = obj.bounds()
        views = object_view_points(
            scene, obj.instance_id, (lo + hi) / 2.0, hi - lo, cfg.sim, cfg.dataset.view_point_radius
        )
        if len(views) == 0:
            continue
        image_goals = []
        if images:
            image_goals = sample_image_goals(
                scene.renderer, obj, views, rng, mg.image_goals_per_instance, cfg.sim.camera_height,
                cfg.sim.hfov_deg, tuple(mg.image_dimensions), cfg.sim.max_tilt_deg,  # type: ignore[arg-type]
                mg.min_frame_coverage, mg.min_object_coverage,
            )  # fmt: skip
        description = described.get(obj.instance_id)
        record = {
            "object_id": f"{obj.category}_{obj.instance_id}",
            "object_category": obj.category,
            "position": _rounded(obj.center),
            "view_points": [{"agent_state": {"position": _rounded(v)}} for v in views],
            "children_object_categories": [],
            "lang_desc": description.text() if description else None,
            "image_goals": [image_goal_record(g) for g in image_goals],
        }
        goals.setdefault(f"{spec.scene_id}_{obj.category}", []).append(record)
        instances[obj.instance_id] = _Instance(record, np.asarray(views, dtype=np.float64), description)
    return goals, instances


def _start(
    scene: LoadedScene, first: np.ndarray, others: list[np.ndarray], cfg: Config, rng: np.random.Generator
) -> tuple[np.ndarray, float] | None:
    """A start whose geodesic to `first` lies in the dataset's range and from which every other
    sub-task's view points are reachable; None if the home has none."""
    nav = scene.nav
    free = np.argwhere(nav.navigable)
    distances = nav.distance_field(first)[free[:, 0], free[:, 1]]
    cells = free[(distances >= cfg.dataset.min_geodesic) & (distances <= cfg.dataset.max_geodesic)]
    for _ in range(8):
        if len(cells) == 0:
            return None
        cell = cells[int(rng.integers(len(cells)))]
        start = nav.grid.cell_to_world(cell, y=0.0)
        if all(np.isfinite(nav.geodesic_distance(start, points)) for points in others):
            return start, float(nav.geodesic_distance(start, first))
    return None


def _episode_record(
    scene_id: str, name: str, index: int, start: np.ndarray, geodesic: float, tasks: list, rng: np.random.Generator
) -> dict[str, Any]:
    yaw = float(rng.uniform(-math.pi, math.pi))
    return {
        "episode_id": f"{scene_id}-{name}-{index:03d}",
        "scene_id": scene_id,
        "start_position": _rounded(start),
        "start_rotation": [round(v, 6) for v in Pose(tuple(start), yaw).rotation],  # type: ignore[arg-type]
        "object_category": None,
        "tasks": tasks,
        "info": {"geodesic_distance": round(geodesic, 4)},
        "goals": [],
    }


def goat_episodes(
    scene: LoadedScene, instances: dict[int, _Instance], cfg: Config, rng: np.random.Generator
) -> list[dict[str, Any]]:
    """GOAT episodes of one home: each sub-task's goal type drawn uniformly from those the home
    can pose (an object goal needs a category, a description goal a described instance, an image
    goal an instance with an image goal)."""
    scene_id = scene.spec.scene_id  # type: ignore[union-attr]
    by_category: dict[str, np.ndarray] = {}
    for instance in instances.values():
        category = instance.record["object_category"]
        by_category[category] = np.concatenate([by_category.get(category, np.zeros((0, 3))), instance.views])
    pools = {
        "object": sorted(by_category),
        "description": sorted(i for i, inst in instances.items() if inst.description is not None),
        "image": sorted(i for i, inst in instances.items() if inst.record["image_goals"]),
    }
    types = [t for t in ("object", "description", "image") if pools[t]]
    episodes: list[dict[str, Any]] = []
    if not types:
        return episodes
    low, high = cfg.multigoal.goat_tasks
    for index in range(cfg.multigoal.goat_episodes_per_home):
        tasks: list[list[Any]] = []
        points: list[np.ndarray] = []
        previous: tuple[str, Any] | None = None
        for _ in range(int(rng.integers(low, high + 1))):
            for _try in range(10):
                kind = types[int(rng.integers(len(types)))]
                choice = pools[kind][int(rng.integers(len(pools[kind])))]
                key = (kind, choice) if kind == "object" else ("instance", choice)
                if key != previous:
                    break
            previous = key
            if kind == "object":
                tasks.append([choice, "object", None])
                points.append(by_category[choice])
                continue
            instance = instances[choice]
            task = [instance.record["object_category"], kind, instance.record["object_id"]]
            if kind == "image":
                task.append(int(rng.integers(len(instance.record["image_goals"]))))
            tasks.append(task)
            points.append(instance.views)
        found = _start(scene, points[0], points[1:], cfg, rng)
        if found is None:
            continue
        episodes.append(_episode_record(scene_id, "goat", index, found[0], found[1], tasks, rng))
    return episodes


def sg3d_episodes(
    scene: LoadedScene, instances: dict[int, _Instance], cfg: Config, rng: np.random.Generator
) -> list[dict[str, Any]]:
    """SG3D activities of one home: a few described instances visited in turn, one step sentence each."""
    scene_id = scene.spec.scene_id  # type: ignore[union-attr]
    described = sorted(i for i, inst in instances.items() if inst.description is not None)
    low, high = cfg.multigoal.sg3d_steps
    episodes: list[dict[str, Any]] = []
    if len(described) < 2:
        return episodes
    for index in range(cfg.multigoal.sg3d_episodes_per_home):
        count = min(int(rng.integers(low, high + 1)), len(described))
        chosen = [described[i] for i in rng.choice(len(described), size=count, replace=False)]
        tasks = []
        for step, instance_id in enumerate(chosen):
            instance = instances[instance_id]
            verb = _FIRST[int(rng.integers(len(_FIRST)))] if step == 0 else _THEN[int(rng.integers(len(_THEN)))]
            sentence = f"{verb} {instance.description.text()}."  # type: ignore[union-attr]
            tasks.append([instance.record["object_category"], "description", instance.record["object_id"], sentence])
        points = [instances[i].views for i in chosen]
        found = _start(scene, points[0], points[1:], cfg, rng)
        if found is None:
            continue
        episodes.append(_episode_record(scene_id, "sg3d", index, found[0], found[1], tasks, rng))
    return episodes


def _rounded(values: Any) -> list[float]:
    return [round(float(v), 4) for v in values]
