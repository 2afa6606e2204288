import gzip
import json

import numpy as np
import pytest

from softnav.config import load_config
from softnav.sim.benchmark import BenchmarkMismatchError, ensure_benchmark, load_episodes
from softnav.sim.env import SceneStore
from softnav.sim.episode_files import EpisodeFileError, read_scene_episodes, write_scene_episodes
from softnav.sim.vocabulary import goal_categories


def test_episodes_are_reachable_in_range_and_use_the_split_vocabulary(micro_benchmark):
    cfg, data_dir = micro_benchmark
    store = SceneStore(data_dir / "homes", cfg.sim)
    for split in ("train", "val_seen", "val_seen_synonyms", "val_unseen"):
        episodes = load_episodes(data_dir, split)
        assert episodes, split
        vocabulary = set(goal_categories(split))
        for episode in episodes:
            assert episode.object_category in vocabulary
            nav = store.get(episode.scene_id).nav
            views = np.concatenate([g.view_points for g in episode.goals])
            assert nav.is_navigable(views).all()
            geodesic = nav.geodesic_distance(np.asarray(episode.start_position), views)
            assert cfg.dataset.min_geodesic <= geodesic <= cfg.dataset.max_geodesic
            assert geodesic == pytest.approx(episode.geodesic_distance, abs=1e-3)
            for goal in episode.goals:  # view points lie within the radius of the object
                assert np.all(np.hypot(*(goal.view_points - goal.position)[:, [0, 2]].T) < 3.0)


def test_generation_is_byte_deterministic_and_resumable(micro_benchmark, tmp_path):
    cfg, data_dir = micro_benchmark
    again = ensure_benchmark(tmp_path / "again", cfg, progress=False)
    for path in sorted(data_dir.rglob("*.gz")) + sorted((data_dir / "homes").glob("*.json")):
        twin = again / path.relative_to(data_dir)
        assert twin.read_bytes() == path.read_bytes(), path.name
    # a killed generation resumes: delete one scene's episodes, mark incomplete, regenerate it
    victim = sorted((again / "val_seen" / "content").glob("*.json.gz"))[0]
    original = victim.read_bytes()
    victim.unlink()
    manifest = json.loads((again / "MANIFEST.json").read_text())
    manifest["complete"] = False
    (again / "MANIFEST.json").write_text(json.dumps(manifest))
    ensure_benchmark(again, cfg, progress=False)
    assert victim.read_bytes() == original


def test_another_config_in_the_same_directory_is_refused(micro_benchmark):
    _, data_dir = micro_benchmark
    other = load_config("micro", ["dataset.episodes_per_home=4"])
    with pytest.raises(BenchmarkMismatchError, match="another configuration"):
        ensure_benchmark(data_dir, other, progress=False)


def test_episode_files_round_trip(micro_benchmark, tmp_path):
    _, data_dir = micro_benchmark
    source = sorted((data_dir / "val_seen" / "content").glob("*.json.gz"))[0]
    with gzip.open(source, "rt") as handle:
        data = json.load(handle)
    copy = tmp_path / "copy.json.gz"
    write_scene_episodes(copy, data["episodes"], data["goals_by_category"])
    assert copy.read_bytes() == source.read_bytes()
    a, b = read_scene_episodes(source, "val_seen"), read_scene_episodes(copy, "val_seen")
    assert [e.episode_id for e in a] == [e.episode_id for e in b]


def _write(path, payload) -> None:
    with gzip.open(path, "wt") as handle:
        json.dump(payload, handle)


def _valid_payload() -> dict:
    goal = {
        "object_id": 3,
        "position": [1.0, 0.5, 1.0],
        "view_points": [{"agent_state": {"position": [1.5, 0.0, 1.0]}}],
    }
    episode = {
        "episode_id": "s-000", "scene_id": "s", "start_position": [0.0, 0.0, 0.0], "start_rotation": [0, 0, 0, 1],
        "object_category": "bed", "info": {"geodesic_distance": 2.0},
    }  # fmt: skip
    return {"episodes": [episode], "goals_by_category": {"s_bed": [goal]}}


@pytest.mark.parametrize(
    "mutate,message",
    [
        (lambda d: d.pop("goals_by_category"), "lacks key"),
        (
            lambda d: d["episodes"][0].pop("start_position"),
            r"episode 0 \(episode_id 's-000'\): the episode lacks key\(s\) \['start_position'\]",
        ),
        (lambda d: d["episodes"][0]["info"].pop("geodesic_distance"), r"episode 0 \(episode_id 's-000'\): info lacks"),
        (lambda d: d["episodes"][0].update(object_category="sofa"), "absent from goals_by_category"),
        (lambda d: d["goals_by_category"]["s_bed"][0].update(view_points=[]), "view_points is empty"),
        (lambda d: d["episodes"][0].update(start_rotation=[0, 0, 1]), "expected 4"),
        (lambda d: d["goals_by_category"]["s_bed"][0]["view_points"][0].pop("agent_state"), "agent_state"),
    ],
)
def test_loader_names_the_file_and_the_missing_key(tmp_path, mutate, message):
    payload = _valid_payload()
    read_scene_episodes_ok = tmp_path / "ok.json.gz"
    _write(read_scene_episodes_ok, payload)
    assert len(read_scene_episodes(read_scene_episodes_ok, "val_seen")) == 1
    mutate(payload)
    bad = tmp_path / "bad.json.gz"
    _write(bad, payload)
    with pytest.raises(EpisodeFileError, match=message) as info:
        read_scene_episodes(bad, "val_seen")
    assert "bad.json.gz" in str(info.value)


def test_loader_rejects_files_that_are_not_gzip_json(tmp_path):
    bad = tmp_path / "plain.json.gz"
    bad.write_text("{}")
    with pytest.raises(EpisodeFileError, match="not a gzip-compressed JSON"):
        read_scene_episodes(bad, "val_seen")
    with pytest.raises(EpisodeFileError, match="no episode files"):
        load_episodes(tmp_path, "val_seen")
    with pytest.raises(ValueError, match="unknown split"):
        load_episodes(tmp_path, "test")
