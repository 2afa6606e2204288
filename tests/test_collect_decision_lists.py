"""Teacher collection on a micro benchmark: lists load, round-trip, carry privileged labels, resume."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from softnav.sim.benchmark import load_episodes, load_home
from softnav.sim.env import NavEnv, SceneStore
from softnav.teacher.collect import (
    CollectionError,
    choose_episodes,
    collect_decision_lists,
    collect_episode,
    is_collected,
    ordered_in_workers,
    strategy_for,
)
from softnav.teacher.decision_lists import load_decision_lists

FEATURE_KEYS = ("object_points", "object_box", "object_ids", "frontier_feats", "frontier_crops", "frontier_ids")


@pytest.fixture(scope="module")
def collected(micro_benchmark, tmp_path_factory):
    cfg, data_dir = micro_benchmark
    out = tmp_path_factory.mktemp("lists")
    first = collect_decision_lists(
        cfg, "micro", [], data_dir, "train", out, episodes=1, strategies=("best", "closest"), progress=False
    )
    second = collect_decision_lists(
        cfg, "micro", [], data_dir, "train", out, episodes=2, strategies=("best", "closest"), progress=False
    )
    return cfg, data_dir, out, first, second


def test_collection_resumes_and_skips_complete_episodes(collected) -> None:
    cfg, data_dir, out, first, second = collected
    assert (first.requested, first.already_done, first.ran) == (1, 0, 1)
    assert (second.requested, second.already_done, second.ran) == (2, 1, 1)
    assert is_collected(out, "train", data_dir, 2) and not is_collected(out, "train", data_dir, 3)
    again = collect_decision_lists(cfg, "micro", [], data_dir, "train", out, episodes=2, progress=False)
    assert (again.ran, again.decisions) == (0, 0)


def test_records_carry_the_teachers_labels(collected) -> None:
    _, data_dir, out, first, second = collected
    lists = load_decision_lists(out)
    assert len(lists.records) == first.decisions + second.decisions > 0
    chosen = choose_episodes(load_episodes(data_dir, "train"), 2)
    assert lists.complete_episodes == [e.episode_id for e in chosen]
    by_episode = {e.episode_id: e for e in chosen}
    for record in lists.records:
        episode = by_episode[record.episode_id]
        assert record.category == record.instruction == episode.object_category
        assert record.strategy == ("best" if record.episode_id == chosen[0].episode_id else "closest")
        assert record.features.object_ids.shape[0] == len(record.object_categories)
        if record.is_object_decision:
            assert record.object_categories[record.target_object] == episode.object_category
    home = load_home(data_dir, chosen[0].scene_id)
    names = {o.category for o in home.objects}
    labelled = [c for r in lists.records for c in r.object_categories if c]
    assert labelled and set(labelled) <= names
    assert any(r.is_object_decision for r in lists.records)
    # the episode frame is recorded, and is the one `episode_frames` rebuilds for older lists
    from softnav.evaluate.encoder_pipeline import episode_frames

    frames = episode_frames(data_dir, "train")
    for record in lists.records:
        recorded, rebuilt = record.features.episode_frame, frames[record.episode_id]
        assert recorded is not None and np.allclose(recorded.origin, rebuilt.origin)
        assert np.allclose(np.cos(recorded.yaw - rebuilt.yaw), 1.0)


def test_lists_round_trip_and_collection_is_deterministic(collected) -> None:
    cfg, data_dir, out, _, _ = collected
    episode = choose_episodes(load_episodes(data_dir, "train"), 2)[0]
    env = NavEnv(cfg.sim, SceneStore(data_dir / "homes", cfg.sim))
    from softnav.teacher.collect import _seed_episode

    _seed_episode(episode.episode_id, cfg.seed)
    fresh = collect_episode(env, cfg, episode, "best", cfg.seed)
    stored = [r for r in load_decision_lists(out).records if r.episode_id == episode.episode_id]
    assert len(fresh) == len(stored)
    for a, b in zip(fresh, stored, strict=True):
        assert a.metadata() == b.metadata()
        for key in FEATURE_KEYS:
            np.testing.assert_array_equal(getattr(a.features, key), getattr(b.features, key))


def test_choices_and_strategies_reject_bad_input(micro_benchmark) -> None:
    _, data_dir = micro_benchmark
    episodes = load_episodes(data_dir, "val_seen")
    picked = choose_episodes(episodes, 2)
    assert len({e.scene_id for e in picked}) == 2  # spread over homes before taking a second from one
    assert [strategy_for(i, ("best", "closest", "mixed")) for i in range(4)] == ["best", "closest", "mixed", "best"]
    with pytest.raises(ValueError, match="only"):
        choose_episodes(episodes, len(episodes) + 1)
    with pytest.raises(ValueError, match="positive"):
        choose_episodes(episodes, 0)
    with pytest.raises(ValueError, match="one of"):
        strategy_for(0, ("greedy",))


def test_collection_workers_keep_order_and_a_dead_one_is_an_error_not_a_hang(monkeypatch) -> None:
    monkeypatch.syspath_prepend(str(Path(__file__).parent))
    import evaluate_kill_script as script

    items = [f"i{k}" for k in range(8)]
    out = list(ordered_in_workers(script.collect_init, script.collect_item, "job", items, 2, {}))
    assert [item for _, item in out] == items and len({pid for pid, _ in out}) <= 2
    with pytest.raises(CollectionError, match="worker process died"):
        list(ordered_in_workers(script.collect_init, script.collect_item, "job", ["a", "die", "b"], 2, {}))
