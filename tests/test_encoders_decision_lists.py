"""Decision-list files: round trip, resumable writing, cut shards discarded, clear errors."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from test_encoders_synthetic import SMALL_FEATURES, make_record, write_synthetic

from softnav.encoders.config import FeatureConfig
from softnav.teacher.decision_lists import (
    MANIFEST,
    DecisionListError,
    DecisionListWriter,
    load_decision_lists,
)


def _same(a, b) -> None:
    assert a.metadata() == b.metadata()
    assert a.features.episode_frame == b.features.episode_frame
    for key in a.features.__dataclass_fields__:
        if key == "episode_frame":
            continue
        x, y = getattr(a.features, key), getattr(b.features, key)
        assert x.dtype == y.dtype and np.array_equal(x, y), key


def test_round_trip(tmp_path) -> None:
    written = write_synthetic(tmp_path, n_scenes=3, decisions_per_scene=6)
    loaded = load_decision_lists(tmp_path)
    assert loaded.features == SMALL_FEATURES
    assert len(loaded.records) == len(written) == 18
    assert loaded.complete_episodes == [f"scene{s}-ep{e}" for s in range(3) for e in range(2)]
    for a, b in zip(written, loaded.records, strict=True):
        _same(a, b)
    manifest = json.loads((tmp_path / MANIFEST).read_text())
    assert manifest["format_version"] == 1 and len(manifest["shards"]) == 2  # 6 episodes, 3 per shard


def test_resume_skips_complete_and_discards_cut_shard(tmp_path) -> None:
    rng = np.random.default_rng(0)
    writer = DecisionListWriter(tmp_path, SMALL_FEATURES, episodes_per_shard=1)
    writer.add(make_record(rng, "s0", "ep0", 0, SMALL_FEATURES))
    writer.end_episode("ep0")  # flushed: on disk
    writer.add(make_record(rng, "s0", "ep1", 0, SMALL_FEATURES))  # never ended: lost on "kill"
    # Simulate a kill in the middle of writing the next shard.
    (tmp_path / "shard-000001.npz").write_bytes(b"PK\x03\x04 truncated")
    (tmp_path / "shard-000002.json.tmp").write_text("{")
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        resumed = DecisionListWriter(tmp_path, SMALL_FEATURES, episodes_per_shard=1)
    assert sorted(resumed.discarded) == ["shard-000001.npz", "shard-000002.json.tmp"]
    assert resumed.completed_episodes == {"ep0"}
    assert resumed.is_complete("ep0") and not resumed.is_complete("ep1")
    with pytest.raises(ValueError, match="already complete"):
        resumed.add(make_record(rng, "s0", "ep0", 1, SMALL_FEATURES))
    resumed.add(make_record(rng, "s0", "ep1", 0, SMALL_FEATURES))
    resumed.end_episode("ep1")
    resumed.end_episode("ep2")  # an episode may end without decisions
    resumed.close()
    loaded = load_decision_lists(tmp_path)
    assert [r.episode_id for r in loaded.records] == ["ep0", "ep1"]
    assert loaded.complete_episodes == ["ep0", "ep1", "ep2"]


def test_writer_rejects_other_features(tmp_path) -> None:
    write_synthetic(tmp_path, 1, 2)
    with pytest.raises(DecisionListError, match="written with features"):
        DecisionListWriter(tmp_path, FeatureConfig(points_per_object=8))
    record = make_record(np.random.default_rng(0), "s", "e", 0, FeatureConfig())
    with pytest.raises(ValueError, match="FeatureConfig"):
        DecisionListWriter(tmp_path / "other", SMALL_FEATURES).add(record)


def test_record_validation() -> None:
    record = make_record(np.random.default_rng(0), "s", "e", 0, SMALL_FEATURES)
    record.best_frontier = record.features.n_frontiers
    with pytest.raises(ValueError, match="best_frontier"):
        record.validate()
    record.best_frontier, record.target_object, record.is_object_decision = 0, -1, True
    with pytest.raises(ValueError, match="disagrees"):
        record.validate()


def _rewrite_json(path, edit) -> None:
    """Edit a shard's JSON and re-sign it in the manifest (so only the edit is wrong)."""
    import hashlib

    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))
    manifest_path = path.parent / MANIFEST
    manifest = json.loads(manifest_path.read_text())
    manifest["shards"][0]["sha256"]["json"] = hashlib.sha256(path.read_bytes()).hexdigest()
    manifest_path.write_text(json.dumps(manifest))


def test_malformed_files_name_file_and_key(tmp_path) -> None:
    write_synthetic(tmp_path, 1, 4)
    shard_json = tmp_path / "shard-000000.json"
    _rewrite_json(shard_json, lambda d: d["decisions"][1].pop("category"))
    with pytest.raises(
        DecisionListError, match=r"shard-000000\.json: decisions\[1\] is missing key\(s\) \['category'\]"
    ):
        load_decision_lists(tmp_path)


def test_checksum_and_manifest_errors(tmp_path) -> None:
    write_synthetic(tmp_path, 1, 4)
    npz = tmp_path / "shard-000000.npz"
    npz.write_bytes(npz.read_bytes()[:-10])
    with pytest.raises(DecisionListError, match=r"shard-000000\.npz: checksum"):
        load_decision_lists(tmp_path)
    manifest = json.loads((tmp_path / MANIFEST).read_text())
    manifest["format_version"] = 99
    (tmp_path / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(DecisionListError, match="format_version 99"):
        load_decision_lists(tmp_path)
    del manifest["shards"]
    (tmp_path / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(DecisionListError, match="missing key 'shards'"):
        load_decision_lists(tmp_path)
    with pytest.raises(DecisionListError, match="no manifest"):
        load_decision_lists(tmp_path / "absent")


def test_missing_array(tmp_path) -> None:
    import hashlib

    write_synthetic(tmp_path, 1, 4)
    npz = tmp_path / "shard-000000.npz"
    with np.load(npz) as data:
        arrays = {k: data[k] for k in data.files if k != "frontier_crops"}
    np.savez(npz, **arrays)
    manifest = json.loads((tmp_path / MANIFEST).read_text())
    manifest["shards"][0]["sha256"]["npz"] = hashlib.sha256(npz.read_bytes()).hexdigest()
    (tmp_path / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(DecisionListError, match=r"shard-000000\.npz: missing array 'frontier_crops'"):
        load_decision_lists(tmp_path)


def test_episode_frame_round_trip_and_fill_in(tmp_path) -> None:
    """Lists collected before the frame was recorded load without one; `with_episode_frames` fills it
    from the episodes and names an episode it has no frame for."""
    from softnav.geometry import EpisodeFrame
    from softnav.teacher.decision_lists import with_episode_frames

    rng = np.random.default_rng(1)
    with DecisionListWriter(tmp_path, SMALL_FEATURES) as writer:
        writer.add(make_record(rng, "s0", "ep0", 0, SMALL_FEATURES))  # with the synthetic frame
        writer.end_episode("ep0")
        writer.add(make_record(rng, "s0", "ep1", 0, SMALL_FEATURES, with_frame=False))
        writer.end_episode("ep1")
    first, second = load_decision_lists(tmp_path).records
    assert first.features.episode_frame == EpisodeFrame((1.0, 0.0, -2.0), 0.5)
    assert second.features.episode_frame is None and "episode_frame" not in second.metadata()
    frame = EpisodeFrame((3.0, 0.0, 4.0), -1.0)
    filled = with_episode_frames([first, second], {"ep1": frame})
    assert filled[0].features.episode_frame == first.features.episode_frame  # a stored frame is kept
    assert filled[1].features.episode_frame == frame
    with pytest.raises(ValueError, match="ep1"):
        with_episode_frames([second], {"ep0": frame})


def test_malformed_episode_frame_is_named(tmp_path) -> None:
    write_synthetic(tmp_path, n_scenes=1, decisions_per_scene=2)
    path = tmp_path / "shard-000000.json"
    meta = json.loads(path.read_text())
    meta["decisions"][0]["episode_frame"] = {"origin": [0.0, 1.0], "yaw": 0.0}
    path.write_text(json.dumps(meta))
    manifest = json.loads((tmp_path / MANIFEST).read_text())
    import hashlib

    manifest["shards"][0]["sha256"]["json"] = hashlib.sha256(path.read_bytes()).hexdigest()
    (tmp_path / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(DecisionListError, match=r"decisions\[0\]: episode_frame"):
        load_decision_lists(tmp_path)
