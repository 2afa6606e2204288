"""SFT sample files: round trip, resumable writing, torn shards, and clear errors on bad files."""

import json
import warnings

import numpy as np
import pytest
from _train_helpers import ENTITY_DIM, make_sample, make_samples, one_thread

from softnav.geometry import EpisodeFrame
from softnav.teacher.sft_samples import (
    MANIFEST,
    SFTSampleError,
    SFTSampleWriter,
    completed_episodes,
    load_sft_samples,
    target_label,
)
from softnav.types import FRONTIER, OBJECT

_threads = pytest.fixture(scope="module", autouse=True)(one_thread)


def _write(directory, samples, per_shard=2):
    with SFTSampleWriter(directory, episodes_per_shard=per_shard) as writer:
        episodes = []
        for s in samples:
            if s.episode_id not in episodes:
                episodes.append(s.episode_id)
            writer.add(s)
        for e in episodes:
            writer.end_episode(e)
    return episodes


def _same(a, b):
    assert (a.episode_id, a.scene_id, a.step, a.category, a.instruction) == (
        b.episode_id, b.scene_id, b.step, b.category, b.instruction,
    )  # fmt: skip
    np.testing.assert_array_equal(np.asarray(a.scene.embeddings), b.scene.embeddings)
    np.testing.assert_array_equal(a.scene.kinds, b.scene.kinds)
    np.testing.assert_array_equal(a.scene.positions, b.scene.positions)
    np.testing.assert_array_equal(a.scene.entity_ids, b.scene.entity_ids)
    assert (a.scene.scores is None) == (b.scene.scores is None)
    if a.scene.scores is not None:
        np.testing.assert_array_equal(a.scene.scores, b.scene.scores)
    assert (a.visual is None) == (b.visual is None)
    if a.visual is not None:
        assert b.visual.dtype == np.float16
        np.testing.assert_array_equal(a.visual, b.visual)
    np.testing.assert_array_equal(a.instruction_embedding, b.instruction_embedding)
    assert a.agent == b.agent and a.frame == b.frame
    np.testing.assert_array_equal(a.target_position, b.target_position)
    assert (a.target_label, a.target_kind, a.target_index, a.extra) == (
        b.target_label, b.target_kind, b.target_index, b.extra,
    )  # fmt: skip


def test_round_trip_keeps_every_field_exactly(tmp_path):
    samples = make_samples(n_scenes=3, per_scene=4)
    assert any(s.visual is None for s in samples) and any(s.visual is not None for s in samples)
    assert any(s.scene.scores is None for s in samples) and any(s.scene.scores is not None for s in samples)
    episodes = _write(tmp_path, samples)
    loaded = load_sft_samples(tmp_path)
    assert len(loaded) == len(samples)
    for a, b in zip(samples, loaded, strict=True):
        _same(a, b)
    assert completed_episodes(tmp_path) == episodes
    assert not list(tmp_path.glob("*.pickle")) and not list(tmp_path.glob("*.pt"))
    manifest = json.loads((tmp_path / MANIFEST).read_text())
    assert manifest["format_version"] == 1 and manifest["dims"]["embedding"] == ENTITY_DIM


def test_label_is_the_episode_frame_coordinate_of_the_target():
    frame = EpisodeFrame((1.0, 0.0, 2.0), np.pi / 2)  # facing world -x: forward is -x, right is -z
    assert target_label(frame, np.array([-2.0, 0.3, 1.0])) == "1.0, 3.0"
    sample = make_sample(np.random.default_rng(3), "e", "s", 0)
    assert sample.target_label == target_label(sample.frame, sample.target_position)
    assert sample.target_xy == tuple(float(v) for v in sample.target_label.split(", "))


def test_writer_resumes_and_drops_a_torn_shard(tmp_path):
    samples = make_samples(n_scenes=2, per_scene=4)  # episodes ep-0-0, ep-0-1, ep-1-0, ep-1-1
    writer = SFTSampleWriter(tmp_path, episodes_per_shard=2)
    for s in samples[:4]:
        writer.add(s)
    writer.end_episode("ep-0-0")
    writer.end_episode("ep-0-1")  # shard 0 written and listed
    (tmp_path / "shard-000001.safetensors").write_bytes(b"half a shard cut by a kill")
    (tmp_path / "shard-000001.json.tmp").write_text("{")
    with pytest.warns(UserWarning, match="discarded"):
        resumed = SFTSampleWriter(tmp_path, episodes_per_shard=2)
    assert sorted(resumed.discarded) == ["shard-000001.json.tmp", "shard-000001.safetensors"]
    assert resumed.completed_episodes == {"ep-0-0", "ep-0-1"}
    with pytest.raises(ValueError, match="already complete"):
        resumed.add(samples[0])
    for s in samples[4:]:
        resumed.add(s)
    resumed.end_episode("ep-1-0")
    resumed.end_episode("ep-1-1")
    resumed.close()
    loaded = load_sft_samples(tmp_path)
    for a, b in zip(samples, loaded, strict=True):
        _same(a, b)


def test_a_pool_loads_home_by_home_whatever_order_it_was_written_in(tmp_path):
    rng = np.random.default_rng(0)
    # written in rounds over two homes, a released dataset's numeric ids among them
    played = [("b", "10"), ("a", "ep-2"), ("b", "9"), ("a", "ep-10")]
    samples = [make_sample(rng, episode, scene, step) for scene, episode in played for step in (0, 1)]
    assert _write(tmp_path, samples) == [e for _, e in played]
    loaded = load_sft_samples(tmp_path)
    assert [(s.scene_id, s.episode_id, s.step) for s in loaded] == [
        ("a", "ep-2", 0), ("a", "ep-2", 1), ("a", "ep-10", 0), ("a", "ep-10", 1),
        ("b", "9", 0), ("b", "9", 1), ("b", "10", 0), ("b", "10", 1),
    ]  # fmt: skip
    assert completed_episodes(tmp_path) == [e for _, e in played]  # the manifest keeps write order


def test_a_pool_keeps_its_provenance_and_refuses_samples_collected_otherwise(tmp_path):
    samples = make_samples(n_scenes=1, per_scene=2)  # one episode, ep-0-0
    teacher = {"teacher": "3d-policy", "teacher_settings": {"recogniser_threshold": 0.5}, "encoder": "ab12"}
    with SFTSampleWriter(tmp_path / "pool", provenance=teacher) as writer:
        writer.add(samples[0])
        writer.end_episode("ep-0-0")
    assert json.loads((tmp_path / "pool" / MANIFEST).read_text())["provenance"] == teacher
    SFTSampleWriter(tmp_path / "pool", provenance=dict(teacher)).close()  # the same collection resumes
    other = {**teacher, "teacher": "best-eligible-frontier"}
    with pytest.raises(ValueError, match="teacher: '3d-policy' there, 'best-eligible-frontier' now"):
        SFTSampleWriter(tmp_path / "pool", provenance=other)
    with pytest.raises(ValueError, match="encoder: 'ab12' there, None now"):
        SFTSampleWriter(tmp_path / "pool", provenance={k: v for k, v in teacher.items() if k != "encoder"})
    # a pool written before provenance was recorded resumes unchecked, and is not stamped after the fact
    _write(tmp_path / "old", samples)
    with SFTSampleWriter(tmp_path / "old", provenance=other):
        pass
    assert "provenance" not in json.loads((tmp_path / "old" / MANIFEST).read_text())


def test_unfinished_episodes_are_not_written(tmp_path):
    samples = make_samples(n_scenes=1, per_scene=4)
    writer = SFTSampleWriter(tmp_path)
    for s in samples:
        writer.add(s)
    writer.end_episode("ep-0-0")
    with pytest.warns(UserWarning, match="unfinished"):
        writer.close()
    assert [s.episode_id for s in load_sft_samples(tmp_path)] == ["ep-0-0", "ep-0-0"]


def test_inconsistent_samples_are_refused_at_add(tmp_path):
    rng = np.random.default_rng(1)
    writer = SFTSampleWriter(tmp_path)
    bad_label = make_sample(rng, "e", "s", 0)
    bad_label.target_label = "0.0, 0.0" if bad_label.target_label != "0.0, 0.0" else "1.0, 1.0"
    with pytest.raises(ValueError, match="target_label"):
        writer.add(bad_label)
    bad_kind = make_sample(rng, "e", "s", 0)
    bad_kind.target_kind = OBJECT if bad_kind.target_kind == FRONTIER else FRONTIER
    with pytest.raises(ValueError, match="target_kind"):
        writer.add(bad_kind)
    bad_index = make_sample(rng, "e", "s", 0)
    bad_index.target_index = 99
    with pytest.raises(ValueError, match="target_index 99"):
        writer.add(bad_index)
    writer.add(make_sample(rng, "e", "s", 0))
    wide = make_sample(rng, "e", "s", 1)
    wide.scene.embeddings = np.zeros((len(wide.scene.kinds), ENTITY_DIM + 1), np.float32)
    with pytest.raises(ValueError, match="embedding width"):
        writer.add(wide)


def _rewrite_json(path, edit):
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def test_malformed_files_name_the_file_and_the_key(tmp_path):
    _write(tmp_path, make_samples(n_scenes=1, per_scene=2), per_shard=4)
    with pytest.raises(SFTSampleError, match="no manifest"):
        load_sft_samples(tmp_path / "nowhere")

    shard_json = tmp_path / "shard-000000.json"
    original = shard_json.read_bytes()
    _rewrite_json(shard_json, lambda d: d["samples"][0].pop("frame_yaw"))
    with pytest.raises(SFTSampleError, match="checksum"):
        load_sft_samples(tmp_path)

    # Same edit with the checksum updated: now the missing key itself is reported.
    import hashlib

    manifest_path = tmp_path / MANIFEST
    manifest = json.loads(manifest_path.read_text())
    manifest["shards"][0]["sha256"]["json"] = hashlib.sha256(shard_json.read_bytes()).hexdigest()
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(SFTSampleError, match=r"shard-000000\.json: samples\[0\] is missing key\(s\) \['frame_yaw'\]"):
        load_sft_samples(tmp_path)
    shard_json.write_bytes(original)
    manifest["shards"][0]["sha256"]["json"] = hashlib.sha256(original).hexdigest()
    manifest_path.write_text(json.dumps(manifest))
    assert len(load_sft_samples(tmp_path)) == 2

    _rewrite_json(manifest_path, lambda d: d.update(format_version=99))
    with pytest.raises(SFTSampleError, match="format_version 99"):
        load_sft_samples(tmp_path)
    _rewrite_json(manifest_path, lambda d: d.update(format_version=1))
    _rewrite_json(manifest_path, lambda d: d.pop("dims"))
    with pytest.raises(SFTSampleError, match=r"manifest\.json: missing key 'dims'"):
        load_sft_samples(tmp_path)
    manifest_path.write_text("{not json")
    with pytest.raises(SFTSampleError, match="not valid JSON"):
        load_sft_samples(tmp_path)


def test_a_shard_with_a_missing_array_is_reported(tmp_path):
    import hashlib

    from safetensors.numpy import load_file, save_file

    _write(tmp_path, make_samples(n_scenes=1, per_scene=2), per_shard=4)
    path = tmp_path / "shard-000000.safetensors"
    arrays = load_file(str(path))
    arrays.pop("entity_ids")
    save_file(arrays, str(path))
    manifest_path = tmp_path / MANIFEST
    manifest = json.loads(manifest_path.read_text())
    manifest["shards"][0]["sha256"]["safetensors"] = hashlib.sha256(path.read_bytes()).hexdigest()
    manifest_path.write_text(json.dumps(manifest))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(SFTSampleError, match=r"shard-000000\.safetensors: missing array 'entity_ids'"):
            load_sft_samples(tmp_path)
