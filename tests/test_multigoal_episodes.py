"""GOAT- and SG3D-style episodes: generated in the released formats, read back by the reader of those
formats; description goals name one instance of their home; image goals show their instance."""

from __future__ import annotations

import dataclasses
import gzip
import json

import numpy as np
import pytest

from softnav.sim.benchmark import load_home, scene_ids
from softnav.sim.descriptions import describe_home, fits
from softnav.sim.env import build_scene
from softnav.sim.episode_files import EpisodeFileError, read_task_scene_episodes, read_task_split
from softnav.sim.image_goals import camera_matrix, camera_quaternion, coverage, goal_intrinsics
from softnav.sim.multigoal import HOME_SPLITS
from softnav.sim.task import GOAT, SG3D
from softnav.sim.vocabulary import goal_categories


def _raw(path):
    with gzip.open(path, "rt") as handle:
        return json.load(handle)


def test_files_hold_the_released_keys_and_load_back(micro_tasks):
    cfg, data_dir = micro_tasks
    for task, splits in HOME_SPLITS.items():
        for split in splits:
            files = sorted((data_dir / task / split / "content").glob("*.json.gz"))
            assert files, (task, split)
            raw = _raw(files[0])
            assert set(raw) == {"episodes", "goals"}  # GOAT's layout: `goals`, not goals_by_category
            instance = next(iter(raw["goals"].values()))[0]
            assert {"object_id", "object_category", "position", "view_points", "lang_desc", "image_goals"} <= set(
                instance
            )
            for episode in raw["episodes"]:
                for t in episode["tasks"]:
                    assert t[1] in ("object", "description", "image")
                    if task == "sg3d":
                        assert t[1] == "description" and isinstance(t[3], str) and len(t) == 4
                    elif t[1] == "image":
                        assert len(t) == 4 and isinstance(t[3], int)
                    else:
                        assert len(t) == 3
            episodes = (GOAT if task == "goat" else SG3D).episodes(data_dir, split)
            assert episodes and len(episodes) == sum(len(_raw(f)["episodes"]) for f in files)
            for episode in episodes:
                lo, hi = cfg.multigoal.goat_tasks if task == "goat" else cfg.multigoal.sg3d_steps
                assert len(episode.subtasks) <= hi and (task == "sg3d" or len(episode.subtasks) >= lo)
                assert episode.goals is episode.subtasks[0].goals


def test_split_rules_hold_for_every_goal(micro_tasks):
    cfg, data_dir = micro_tasks
    for task, splits in HOME_SPLITS.items():
        reader = GOAT if task == "goat" else SG3D
        for split, home_split in splits.items():
            allowed = set(goal_categories(home_split))
            for episode in reader.episodes(data_dir, split):
                assert episode.scene_id in scene_ids(cfg, home_split)
                assert {s.category for s in episode.subtasks} <= allowed


def test_every_subtask_is_reachable_and_the_first_geodesic_is_stored(micro_tasks):
    cfg, data_dir = micro_tasks
    scene = build_scene(load_home(data_dir, "seen-000"), dataclasses.replace(cfg.sim, renderer="embree"))
    for episode in GOAT.episodes(data_dir, "val_seen") + SG3D.episodes(data_dir, "val"):
        if episode.scene_id != "seen-000":
            continue
        distances = [
            scene.nav.geodesic_distance(np.asarray(episode.start_position), g.points) for g in GOAT.subgoals(episode)
        ]
        assert all(np.isfinite(distances))
        assert abs(distances[0] - episode.geodesic_distance) < 0.02  # positions are stored to 0.1 mm
        assert cfg.dataset.min_geodesic - 0.02 <= distances[0] <= cfg.dataset.max_geodesic + 0.02


def test_description_goals_name_exactly_one_instance_of_their_home(micro_tasks):
    _, data_dir = micro_tasks
    checked = 0
    for split, task in (("val_seen", GOAT), ("train", GOAT), ("val", SG3D)):
        for episode in task.episodes(data_dir, split):
            spec = load_home(data_dir, episode.scene_id)
            described = describe_home(spec)
            for sub in episode.subtasks:
                if sub.goal_type != "description":
                    continue
                instance = spec.object(sub.goals[0].object_id)
                description = described[instance.instance_id]
                assert description.text() in sub.text
                assert [o.instance_id for o in spec.objects if fits(spec, o, description)] == [instance.instance_id]
                checked += 1
    assert checked >= 5


def test_an_ambiguous_description_is_never_given():
    """Two instances alike in colour, room and neighbour: neither gets a description."""
    from softnav.sim.homes import HomeObject, HomeSpec, Room

    def obj(i, category, x, color=(50, 90, 190)):
        return HomeObject(i, category, 0, (x, 0.4, 0.0), (0.6, 0.8, 0.6), 0.0, "box", color, "free")

    rooms = [Room(0, "bedroom", (-5.0, -5.0, 5.0, 5.0), (100, 100, 100))]
    home = HomeSpec("h", "val_seen", 0, 2.6, 0.1, (1, 1, 1), (1, 1, 1), rooms, [], [
        obj(1, "armchair", -1.0), obj(2, "armchair", 1.0), obj(3, "bed", 0.0), obj(4, "armchair", 4.0, (190, 40, 40)),
    ])  # fmt: skip
    described = describe_home(home)
    assert 1 not in described and 2 not in described  # both blue, both next to the bed
    assert 4 not in described  # red, but nothing of another category within reach
    home.objects.append(obj(5, "lamp", 4.0 + 0.9))
    assert describe_home(home)[4].text() == "the red armchair next to the lamp in the bedroom"


MIN_FRAME_COVERAGE = 0.01


def test_image_goals_show_their_instance(micro_tasks):
    cfg, data_dir = micro_tasks
    scenes = {}
    seen = 0
    for split in HOME_SPLITS["goat"]:
        for episode in GOAT.episodes(data_dir, split):
            for sub in episode.subtasks:
                if sub.goal_type != "image":
                    continue
                if episode.scene_id not in scenes:
                    spec = load_home(data_dir, episode.scene_id)
                    scenes[episode.scene_id] = (
                        spec,
                        build_scene(spec, dataclasses.replace(cfg.sim, renderer="embree")),
                    )
                spec, scene = scenes[episode.scene_id]
                goal = sub.image
                pose = camera_matrix(goal.position, goal.rotation)
                frame, share = coverage(
                    scene.renderer, spec.object(sub.goals[0].object_id), pose, goal_intrinsics(goal)
                )
                assert frame >= MIN_FRAME_COVERAGE and frame == pytest.approx(goal.frame_coverage, abs=2e-4)
                assert share >= cfg.multigoal.min_object_coverage
                seen += 1
    assert seen >= 5


def test_camera_rotation_agrees_with_the_agent_camera():
    from softnav.geometry import camera_to_world

    matrix = camera_matrix([1.0, 2.31, 3.0], camera_quaternion(0.7, -0.3))
    assert np.allclose(matrix, camera_to_world(np.array([1.0, 1.0, 3.0]), 0.7, -0.3, 1.31))


def test_reader_names_the_file_and_task_of_a_bad_entry(tmp_path, micro_tasks):
    _, data_dir = micro_tasks
    source = sorted((data_dir / "goat" / "val_seen" / "content").glob("*.json.gz"))[0]
    raw = _raw(source)
    raw["episodes"][0]["tasks"][0] = [raw["episodes"][0]["tasks"][0][0], "smell", None]
    bad = tmp_path / "val_seen" / "content" / source.name
    bad.parent.mkdir(parents=True)
    bad.write_bytes(gzip.compress(json.dumps(raw).encode()))
    with pytest.raises(EpisodeFileError, match=r"task 0: goal type 'smell'"):
        read_task_scene_episodes(bad, "val_seen")
    with pytest.raises(EpisodeFileError, match="no episode files"):
        read_task_split(tmp_path, "val_unseen")


def test_reader_reads_mtu3d_renamed_goals_and_sg3d_step_sentences(tmp_path):
    """MTU3D renames `goals` to `goals_by_category`; an SG3D task's fourth element is its sentence."""
    goal = {"object_id": "cup_3", "object_category": "cup", "position": [1, 0, 1],
            "view_points": [{"agent_state": {"position": [1, 0, 0.5]}}], "lang_desc": None}  # fmt: skip
    episode = {"episode_id": 0, "scene_id": "hm3d/val/00800-TEEsavR23oF/TEEsavR23oF.basis.glb",
               "start_position": [0, 0, 0], "start_rotation": [0, 0, 0, 1],
               "tasks": [["cup", "description", "cup_3", "Go to the counter to get a cup."]]}  # fmt: skip
    path = tmp_path / "s.json.gz"
    path.write_bytes(gzip.compress(json.dumps({"episodes": [episode], "goals_by_category": {"x": [goal]}}).encode()))
    (spec,) = read_task_scene_episodes(path, "val")
    assert spec.subtasks[0].text == "Go to the counter to get a cup." and spec.subtasks[0].goals[0].object_id == 3
    assert spec.episode_id == "TEEsavR23oF:0" and np.isnan(spec.geodesic_distance)
