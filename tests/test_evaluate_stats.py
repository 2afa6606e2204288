"""Paired bootstrap on result sets whose answer is known."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from softnav.evaluate.results import append_result
from softnav.evaluate.stats import (
    PairingError,
    cluster_ratio_ci,
    compare_files,
    paired_bootstrap,
    paired_median_bootstrap,
    paired_ratio_bootstrap,
)


def runs(success_a: np.ndarray, success_b: np.ndarray, spl_a=None, spl_b=None) -> tuple[list[dict], list[dict]]:
    spl_a = success_a * 0.5 if spl_a is None else spl_a
    spl_b = success_b * 0.5 if spl_b is None else spl_b
    a = [
        {"episode_id": f"ep{i}", "success": float(s), "spl": float(p)}
        for i, (s, p) in enumerate(zip(success_a, spl_a, strict=True))
    ]
    b = [
        {"episode_id": f"ep{i}", "success": float(s), "spl": float(p)}
        for i, (s, p) in enumerate(zip(success_b, spl_b, strict=True))
    ]
    return a, b


def test_identical_runs_give_zero_delta_and_p_one() -> None:
    rng = np.random.default_rng(1)
    success = (rng.random(80) < 0.6).astype(float)
    a, _ = runs(success, success, spl_a=success * rng.random(80))
    result = paired_bootstrap(a, list(reversed(a)), resamples=2000, seed=3)
    for metric in ("sr", "spl"):
        m = result.metrics[metric]
        assert m.delta == 0.0 and m.delta_ci == (0.0, 0.0)
        assert m.p_value == 1.0  # every resampled delta is 0, i.e. <= 0
        assert m.mean_a == m.mean_b and m.ci_a == m.ci_b
    assert result.only_a == result.only_b == 0
    assert result.shared_successes == int(success.sum())


def test_b_succeeding_wherever_a_fails_is_significant() -> None:
    rng = np.random.default_rng(2)
    success_a = (rng.random(100) < 0.5).astype(float)
    result = paired_bootstrap(*runs(success_a, np.ones(100)), resamples=10_000, seed=0)
    sr = result.metrics["sr"]
    assert sr.p_value < 0.001
    assert sr.p_value == pytest.approx(1 / 10_001)  # the +1 floor: no resample had delta <= 0
    assert sr.delta == pytest.approx(1.0 - success_a.mean())
    assert sr.delta_ci[0] > 0.0
    assert result.only_b == int(100 - success_a.sum()) and result.only_a == 0


def test_b_worse_gives_large_p() -> None:
    rng = np.random.default_rng(4)
    success_b = (rng.random(100) < 0.4).astype(float)
    result = paired_bootstrap(*runs(np.ones(100), success_b), resamples=2000)
    assert result.metrics["sr"].p_value > 0.999
    assert result.metrics["sr"].delta_ci[1] < 0.0


def test_confidence_intervals_cover_the_true_values_about_95_percent() -> None:
    rng = np.random.default_rng(5)
    trials, n = 150, 60
    cover_mean = cover_delta = 0
    for t in range(trials):
        latent = rng.random(n)
        a, b = runs((latent < 0.6).astype(float), (latent < 0.7).astype(float))  # true delta 0.1
        m = paired_bootstrap(a, b, metrics=("sr",), resamples=1000, seed=t).metrics["sr"]
        cover_mean += m.ci_a[0] <= 0.6 <= m.ci_a[1]
        cover_delta += m.delta_ci[0] <= 0.1 <= m.delta_ci[1]
    assert 0.88 <= cover_mean / trials <= 0.995
    assert 0.85 <= cover_delta / trials <= 0.995


def test_seeded_and_json_shaped() -> None:
    rng = np.random.default_rng(6)
    a, b = runs((rng.random(50) < 0.5).astype(float), (rng.random(50) < 0.6).astype(float))
    one = paired_bootstrap(a, b, resamples=1000, seed=7).to_json()
    two = paired_bootstrap(a, b, resamples=1000, seed=7).to_json()
    assert one == two
    json.dumps(one)
    for metric in ("sr", "spl"):
        assert set(one[metric]) == {"mean_a", "mean_b", "ci_a", "ci_b", "delta", "delta_ci", "p_value"}
        assert one[metric]["ci_a"][0] <= one[metric]["mean_a"] <= one[metric]["ci_a"][1]
    assert {"n", "shared_successes", "only_a", "only_b"} <= set(one)
    assert one["n"] == 50
    assert one["shared_successes"] + one["only_a"] + one["only_b"] + one["neither"] == 50


def test_mismatched_runs_name_the_missing_ids() -> None:
    a, b = runs(np.ones(5), np.ones(5))
    with pytest.raises(PairingError, match=r"missing from B: \['ep4'\].*missing from A: \['ep9'\]"):
        paired_bootstrap(a, [*b[:4], {"episode_id": "ep9", "success": 1.0, "spl": 0.5}])


def test_generic_and_unknown_metrics() -> None:
    a, b = runs(np.ones(10), np.ones(10))
    for i, r in enumerate(b):
        r["steps"] = 10 + i
    for r in a:
        r["steps"] = 10
    result = paired_bootstrap(a, b, metrics=("steps",), resamples=500)
    assert result.metrics["steps"].delta == pytest.approx(4.5)
    with pytest.raises(ValueError, match="metric 'nope'"):
        paired_bootstrap(a, b, metrics=("nope",), resamples=500)


def _record(eid: str, split: str, success: float) -> dict:
    return {
        "episode_id": eid, "scene_id": "s", "split": split, "object_category": "chair", "success": success,
        "spl": 0.5 * success, "soft_spl": 0.5, "distance_to_goal": 0.0, "path_length": 1.0,
        "geodesic_distance": 1.0, "steps": 3, "decisions": 1, "agent": "x", "seed": 0,
    }  # fmt: skip


def test_compare_files_per_split(tmp_path: Path) -> None:
    for name, success in (("a.jsonl", 0.0), ("b.jsonl", 1.0)):
        for i in range(6):
            append_result(tmp_path / name, _record(f"e{i}", "val_seen" if i < 4 else "val_unseen", success))
    append_result(tmp_path / "a.jsonl", _record("extra", "val_unseen", 0.0))
    result = compare_files(tmp_path / "a.jsonl", tmp_path / "b.jsonl", split="val_seen", resamples=500)
    assert result.n == 4 and result.metrics["sr"].delta == 1.0
    with pytest.raises(PairingError, match=r"missing from .*b\.jsonl: \['extra'\]"):
        compare_files(tmp_path / "a.jsonl", tmp_path / "b.jsonl", split="val_unseen", resamples=500)


def test_ratio_bootstrap_pools_trials_and_resamples_whole_clusters() -> None:
    # 40 episodes of 1 to 5 sub-tasks; B wins one more sub-task than A in every even episode
    rng = np.random.default_rng(5)
    trials = rng.integers(1, 6, 40).astype(float)
    a = np.floor(trials / 2)
    b = a + (np.arange(40) % 2 == 0)
    result = paired_ratio_bootstrap(a, b, trials, resamples=5000, seed=1)
    assert result.rate_a == pytest.approx(a.sum() / trials.sum())  # pooled, not a mean of per-episode rates
    assert result.delta == pytest.approx(20 / trials.sum())
    assert result.p_b_better == pytest.approx(1 / 5001)  # B is never worse in any cluster
    assert result.p_a_better > 0.999
    assert 0.0 < result.delta_ci[0] < result.delta < result.delta_ci[1]
    assert (result.clusters, result.trials) == (40, int(trials.sum()))
    same = paired_ratio_bootstrap(a, a, trials, resamples=1000)
    assert same.delta == 0.0 and same.delta_ci == (0.0, 0.0) and same.p_b_better == same.p_a_better == 1.0
    # seeded: the same draw twice
    assert paired_ratio_bootstrap(a, b, trials, resamples=1000, seed=7) == paired_ratio_bootstrap(
        a, b, trials, resamples=1000, seed=7
    )


def test_ratio_bootstrap_refuses_impossible_counts() -> None:
    with pytest.raises(ValueError, match="one length"):
        paired_ratio_bootstrap([1.0, 0.0], [1.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="0 <= successes <= trials"):
        paired_ratio_bootstrap([2.0], [1.0], [1.0])
    with pytest.raises(ValueError, match="no cluster holds a trial"):
        paired_ratio_bootstrap([0.0], [0.0], [0.0])


def test_cluster_ratio_interval_pools_trials_and_widens_when_clusters_disagree() -> None:
    trials = np.array([4.0, 1.0, 3.0, 2.0] * 10)
    agreeing = trials / 2  # every episode at one half
    assert cluster_ratio_ci(agreeing, trials, resamples=1000) == pytest.approx((0.5, 0.5))
    split = np.where(np.arange(40) % 2 == 0, trials, 0.0)  # episodes all right or all wrong
    low, high = cluster_ratio_ci(split, trials, resamples=5000, seed=1)
    pooled = split.sum() / trials.sum()  # 0.7: the 4- and 3-trial episodes are the right ones
    assert pooled == pytest.approx(0.7) and low < pooled < high and high - low > 0.1
    assert cluster_ratio_ci(split, trials, resamples=1000, seed=7) == cluster_ratio_ci(split, trials, 1000, seed=7)
    with pytest.raises(ValueError, match="0 <= successes <= trials"):
        cluster_ratio_ci([2.0], [1.0])
    with pytest.raises(ValueError, match="one length"):
        cluster_ratio_ci([1.0, 0.0], [1.0])
    with pytest.raises(ValueError, match="resamples must be an integer >= 100"):
        cluster_ratio_ci([1.0], [1.0], resamples=10)


def test_median_bootstrap_finds_a_lower_median_and_not_an_equal_one() -> None:
    rng = np.random.default_rng(3)
    a = rng.uniform(0.5, 3.0, size=100)
    lower = paired_median_bootstrap(a, a - 0.4, resamples=2_000, seed=1)  # every item 0.4 lower
    assert lower.delta == pytest.approx(-0.4) and lower.p_b_lower < 0.01
    assert lower.delta_ci[0] <= -0.4 + 1e-9 and lower.delta_ci[1] >= -0.4 - 1e-9 and lower.n == 100
    same = paired_median_bootstrap(a, a, resamples=2_000, seed=1)
    assert same.delta == 0.0 and same.p_b_lower == 1.0  # no resample says B is lower
    higher = paired_median_bootstrap(a, a + 0.4, resamples=2_000, seed=1)
    assert higher.p_b_lower == 1.0
    assert paired_median_bootstrap(a, a - 0.4, resamples=2_000, seed=1) == lower  # seeded
    with pytest.raises(ValueError, match="one length"):
        paired_median_bootstrap(a, a[:-1])
    with pytest.raises(ValueError, match="finite"):
        paired_median_bootstrap([1.0, float("nan")], [1.0, 2.0])
