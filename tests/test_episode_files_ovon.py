"""HM3D-OVON episode files as OVON's generator writes them load; every malformed variant fails with
one line naming the file, the episode and the key."""

from __future__ import annotations

import copy
import gzip
import json

import numpy as np
import pytest

from softnav.sim.episode_files import EpisodeFileError, read_scene_episodes, read_split

SCENE = "hm3d/val/00800-TEEsavR23oF/TEEsavR23oF.basis.glb"


def _view(x: float, z: float) -> dict:
    # as the generator writes a view point: agent state with rotation, plus its iou
    return {"agent_state": {"position": [x, 0.1, z], "rotation": [0.0, 0.7, 0.0, 0.7]}, "iou": 0.12}


def _goal(category: str, semantic_id: int, x: float, z: float) -> dict:
    return {
        "object_category": category,
        "object_id": f"{category}_{semantic_id}",
        "position": [x, 0.6, z],
        "view_points": [_view(x + 0.5, z), _view(x, z + 0.5)],
    }


def _episode(episode_id: int, category: str, children: list[str]) -> dict:
    return {
        "episode_id": str(episode_id),
        "scene_id": SCENE,
        "scene_dataset_config": "./data/scene_datasets/hm3d/hm3d_annotated_basis.scene_dataset_config.json",
        "additional_obj_config_paths": [],
        "start_position": [1.0 + episode_id, 0.1, -2.0],
        "start_rotation": [0.0, 0.38268343, 0.0, 0.92387953],
        "info": {"geodesic_distance": 6.5 + episode_id, "euclidean_distance": 4.0},
        "goals": [],
        "start_room": None,
        "shortest_paths": None,
        "object_category": category,
        "children_object_categories": children,
    }


def released_payload() -> dict:
    """One scene file in OVON's released form: goal keys by scene file name and category, string
    object ids, ids numbered from 0 in the file, a category with children, extra fields."""
    name = "TEEsavR23oF.basis.glb"
    return {
        "episodes": [_episode(0, "table", ["desk", "coffee table"]), _episode(1, "couch", []), _episode(2, "desk", [])],
        "goals_by_category": {
            f"{name}_table": [_goal("table", 41, 3.0, -4.0)],
            f"{name}_desk": [_goal("desk", 7, -1.0, 2.0), _goal("desk", 9, 5.0, 5.0)],
            f"{name}_couch": [_goal("couch", 12, 0.0, 0.0)],
        },
        "category_to_task_category_id": {"table": 0, "couch": 1, "desk": 2},
        "category_to_scene_annotation_category_id": {"table": 0, "couch": 1, "desk": 2},
    }


def _write(path, payload) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with gzip.open(path, "wt", encoding="utf-8") as handle:
        json.dump(payload, handle)


def test_a_released_file_loads_with_scene_qualified_ids_and_children_goals(tmp_path):
    path = tmp_path / "TEEsavR23oF.json.gz"
    _write(path, released_payload())
    episodes = read_scene_episodes(path, "val_seen")
    assert [e.episode_id for e in episodes] == ["TEEsavR23oF:0", "TEEsavR23oF:1", "TEEsavR23oF:2"]
    table, couch, desk = episodes
    assert table.scene_id == SCENE and table.split == "val_seen" and table.object_category == "table"
    # the table's own goal, then its child category's two desks ("coffee table" has no goals: skipped)
    assert [g.object_id for g in table.goals] == [41, 7, 9]
    assert table.children_object_categories == ("desk", "coffee table")
    assert len(np.concatenate([g.view_points for g in table.goals])) == 6
    assert [g.object_id for g in couch.goals] == [12] and [g.object_id for g in desk.goals] == [7, 9]
    assert table.geodesic_distance == pytest.approx(6.5)
    assert table.start_pose.yaw == pytest.approx(np.pi / 4, abs=1e-6)


def test_two_scene_files_numbered_from_zero_pool_into_one_split(tmp_path):
    other = released_payload()
    for episode in other["episodes"]:
        episode["scene_id"] = "hm3d/val/00802-wcojb4TFT35/wcojb4TFT35.basis.glb"
    other["goals_by_category"] = {
        k.replace("TEEsavR23oF", "wcojb4TFT35"): v for k, v in other["goals_by_category"].items()
    }
    content = tmp_path / "val_seen" / "content"
    _write(content / "TEEsavR23oF.json.gz", released_payload())
    _write(content / "wcojb4TFT35.json.gz", other)
    ids = [e.episode_id for e in read_split(tmp_path, "val_seen")]
    assert len(ids) == len(set(ids)) == 6
    assert ids[3:] == ["wcojb4TFT35:0", "wcojb4TFT35:1", "wcojb4TFT35:2"]


def test_habitat_integer_object_ids_and_the_embedded_benchmark_ids_load_unchanged(tmp_path):
    payload = released_payload()
    for goals in payload["goals_by_category"].values():
        for goal in goals:
            goal["object_id"] = int(goal["object_id"].rsplit("_", 1)[1])
    payload["episodes"][1]["episode_id"] = "TEEsavR23oF-007"  # an id that names its scene is kept
    path = tmp_path / "TEEsavR23oF.json.gz"
    _write(path, payload)
    episodes = read_scene_episodes(path, "val_seen")
    assert episodes[0].goals[0].object_id == 41
    assert episodes[1].episode_id == "TEEsavR23oF-007"


def test_the_embedded_benchmark_is_written_in_the_released_form_and_reads_through_the_same_loader(micro_benchmark):
    _, data_dir = micro_benchmark
    path = sorted((data_dir / "val_seen" / "content").glob("*.json.gz"))[0]
    with gzip.open(path, "rt") as handle:
        raw = json.load(handle)
    scene = path.name[: -len(".json.gz")]
    assert all(key.startswith(f"{scene}_") for key in raw["goals_by_category"])
    goal = next(iter(raw["goals_by_category"].values()))[0]
    assert goal["object_id"] == f"{goal['object_category']}_{int(goal['object_id'].rsplit('_', 1)[1])}"
    assert all(e["children_object_categories"] == [] for e in raw["episodes"])
    episodes = read_split(data_dir, "val_seen")
    assert all(e.episode_id.startswith(f"{e.scene_id}-") for e in episodes)  # ids kept as generated
    ids = {int(g["object_id"].rsplit("_", 1)[1]) for goals in raw["goals_by_category"].values() for g in goals}
    assert {g.object_id for e in episodes if e.scene_id == scene for g in e.goals} <= ids


GOALS = "goals_by_category['TEEsavR23oF.basis.glb_table'][0]"


@pytest.mark.parametrize(
    "mutate,episode,key",
    [
        (lambda d: d["episodes"][1].pop("start_position"), "episode 1 (episode_id '1')", "['start_position']"),
        (lambda d: d["episodes"][0]["info"].pop("geodesic_distance"), "episode 0 (episode_id '0')", "info lacks"),
        (lambda d: d["episodes"][0].pop("episode_id"), "episode 0:", "['episode_id']"),
        (
            lambda d: d["goals_by_category"]["TEEsavR23oF.basis.glb_table"][0].update(object_id="table_x"),
            "episode 0 (episode_id '0')",
            f"{GOALS}.object_id 'table_x'",
        ),
        (
            lambda d: d["goals_by_category"]["TEEsavR23oF.basis.glb_table"][0].update(object_id="table_0"),
            "episode 0 (episode_id '0')",
            "semantic ids start at 1",
        ),
        (
            lambda d: d["episodes"][2].update(object_category="armchair"),
            "episode 2 (episode_id '2')",
            "key 'TEEsavR23oF.basis.glb_armchair' is absent",
        ),
        (
            lambda d: d["goals_by_category"]["TEEsavR23oF.basis.glb_desk"][1].update(view_points=[]),
            "episode 0 (episode_id '0')",  # the first episode that needs the desks: the table's children
            "goals_by_category['TEEsavR23oF.basis.glb_desk'][1].view_points is empty",
        ),
        (
            lambda d: d["goals_by_category"]["TEEsavR23oF.basis.glb_couch"][0]["view_points"][0].pop("agent_state"),
            "episode 1 (episode_id '1')",
            "view_points[0] lacks key(s) ['agent_state']",
        ),
        (
            lambda d: d["episodes"][1].update(start_rotation=[0.5, 0.5, 0.5, 0.5]),
            "episode 1 (episode_id '1')",
            "not a rotation about +y",
        ),
        (
            lambda d: d["episodes"][1].update(children_object_categories="desk"),
            "episode 1 (episode_id '1')",
            "children_object_categories",
        ),
        (lambda d: d["episodes"][1].update(episode_id="0"), "'TEEsavR23oF:0'", "already appears"),
    ],
)
def test_every_malformed_variant_is_one_line_naming_file_episode_and_key(tmp_path, mutate, episode, key):
    payload = copy.deepcopy(released_payload())
    mutate(payload)
    content = tmp_path / "val_seen" / "content"
    _write(content / "TEEsavR23oF.json.gz", payload)
    with pytest.raises(EpisodeFileError) as info:
        read_split(tmp_path, "val_seen")
    message = str(info.value)
    assert "\n" not in message
    assert "TEEsavR23oF.json.gz" in message and episode in message and key in message, message
