"""The decodability probe: it recovers known positions from tokens that carry them, finds nothing
in tokens that do not, and its held-out split follows the encoder's."""

from __future__ import annotations

import numpy as np
import pytest
from test_encoders_synthetic import SYNTHETIC_FRAME, write_synthetic

from softnav.encoders.config import SceneEncoderConfig
from softnav.encoders.scene import SceneEncoder
from softnav.encoders.text import TextEncoder
from softnav.evaluate.probe import (
    RidgeProbe,
    choose_alpha,
    collect_tokens,
    format_report,
    held_out_split,
    probe,
    probe_report,
    score,
)
from softnav.policy.projector import Projector
from softnav.teacher.decision_lists import load_decision_lists


def _homes(rng: np.random.Generator, n_homes: int, per_home: int) -> tuple[np.ndarray, np.ndarray]:
    """Episode-frame coordinates of entities in several homes (each home its own offset)."""
    xy = np.concatenate([rng.uniform(-8, 8, (per_home, 2)) + rng.uniform(-3, 3, 2) for _ in range(n_homes)])
    return xy, np.repeat([f"home{h}" for h in range(n_homes)], per_home)


def _positional_tokens(rng: np.random.Generator, xy: np.ndarray, d: int = 64) -> np.ndarray:
    """Tokens that carry the position linearly, mixed with content that has nothing to do with it."""
    mix = rng.normal(size=(2, d))
    return xy @ mix + 0.5 * rng.normal(size=(len(xy), d)) @ np.diag(rng.uniform(0.5, 2, d))


def test_probe_recovers_known_positions() -> None:
    rng = np.random.default_rng(0)
    fit_xy, fit_homes = _homes(rng, 8, 200)
    test_xy, _ = _homes(rng, 3, 200)
    embed = rng.normal(size=(2, 64))
    noise = np.diag(rng.uniform(0.5, 2, 64))

    def tokens(xy: np.ndarray) -> np.ndarray:
        return xy @ embed + 0.3 * rng.normal(size=(len(xy), 64)) @ noise

    result = probe(tokens(fit_xy), fit_xy, fit_homes, tokens(test_xy), test_xy)
    assert result["r2"] > 0.99 and result["median_error_m"] < 0.2, result
    assert result["n"] == 600 and result["n_fit"] == 1600


def test_tokens_without_position_information_score_zero() -> None:
    """The test that can fail: tokens independent of the position give R² ≈ 0 and the mean's error."""
    rng = np.random.default_rng(1)
    fit_xy, fit_homes = _homes(rng, 8, 200)
    test_xy, _ = _homes(rng, 3, 200)
    result = probe(rng.normal(size=(1600, 64)), fit_xy, fit_homes, rng.normal(size=(600, 64)), test_xy)
    mean_only = score(np.broadcast_to(fit_xy.mean(0), test_xy.shape), test_xy)
    assert abs(result["r2"]) < 0.05, result
    assert result["median_error_m"] > 0.9 * mean_only["median_error_m"]
    assert result["alpha"] >= 1000.0  # grouped CV shrinks a useless read-out toward the mean


def test_score_known_answer() -> None:
    y = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0], [2.0, 2.0]])
    perfect = score(y, y)
    assert perfect["r2"] == 1.0 and perfect["median_error_m"] == 0.0
    mean = score(np.full_like(y, 1.0), y)
    assert mean["r2"] == 0.0 and mean["median_error_m"] == pytest.approx(np.sqrt(2))


def test_ridge_and_alpha_choice() -> None:
    rng = np.random.default_rng(2)
    x = rng.normal(size=(300, 5))
    y = x @ rng.normal(size=(5, 2)) + 3.0
    fitted = RidgeProbe.fit(x, y, 1e-6)
    assert np.allclose(fitted.predict(x), y, atol=1e-4)
    groups = np.repeat(np.arange(6), 50)
    assert choose_alpha(x, y, groups) == 1e-4  # exact linear data: the least shrinkage wins
    with pytest.raises(ValueError, match="finite"):
        RidgeProbe.fit(np.full((4, 2), np.nan), np.zeros((4, 2)), 1.0)
    with pytest.raises(ValueError, match="same n"):
        RidgeProbe.fit(np.zeros((4, 2)), np.zeros((3, 2)), 1.0)


def test_held_out_split_follows_the_encoder_summary(tmp_path) -> None:
    write_synthetic(tmp_path, n_scenes=4, decisions_per_scene=2)
    records = load_decision_lists(tmp_path).records
    fit, test = held_out_split(records, {"train_scenes": ["scene0", "scene1", "scene2"], "val_scenes": ["scene3"]}, "x")
    assert {r.scene_id for r in fit} == {"scene0", "scene1", "scene2"} and {r.scene_id for r in test} == {"scene3"}
    with pytest.raises(ValueError, match="held-out homes"):
        held_out_split(records, {"train_scenes": ["scene0"], "val_scenes": ["other"]}, "lists")
    with pytest.raises(ValueError, match="val_scenes is empty"):
        held_out_split(records, {"train_scenes": ["scene0"], "val_scenes": []}, "lists")


def test_collect_tokens_pairs_each_token_with_its_episode_coordinate(tmp_path) -> None:
    write_synthetic(tmp_path, n_scenes=3, decisions_per_scene=4)
    records = load_decision_lists(tmp_path).records
    cfg = SceneEncoderConfig(embed_dim=32, num_layers=1, num_heads=4, point_hidden=16, crop_hidden=8)
    encoder = SceneEncoder(cfg, TextEncoder()).eval()
    tokens = collect_tokens(encoder, records, Projector(32, 48), batch_size=5)
    raw, xy, homes = tokens.arrays("object", "raw")
    projected, _, _ = tokens.arrays("object", "projected")
    assert raw.shape == (sum(r.features.n_objects for r in records), 32) and projected.shape == (len(raw), 48)
    first = records[0].features
    expected = SYNTHETIC_FRAME.to_episode(first.object_positions)
    assert np.allclose(xy[: first.n_objects], expected)
    assert set(homes) == {"scene0", "scene1", "scene2"}
    single, _ = encoder.encode_features(first, records[0].instruction)
    assert np.allclose(raw[: first.n_objects], single.embeddings[first.n_frontiers :].numpy(), atol=1e-5)
    report = probe_report(tokens, tokens)
    assert set(report) == {"frontier", "object"} and set(report["object"]) == {
        "raw",
        "projected",
        "mean",
        "raw_egocentric",
    }
    assert len(format_report(report)) == 8
    _, ego, _ = tokens.arrays("object", "raw", "egocentric")
    assert np.allclose(ego[: first.n_objects], first.object_box[:, [0, 2]])
