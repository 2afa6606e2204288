"""C5's number: K-means agreement (adjusted Rand index) of a representation with the raw tokens."""

import numpy as np
import pytest
from _train_helpers import make_base_lm, make_samples, one_thread, tiny_sft_config

from softnav.evaluate.cluster_agreement import cluster_agreement, entity_representations
from softnav.train.sft import train_sft

_threads = pytest.fixture(autouse=True)(one_thread)


def _blobs(n_per: int = 40, k: int = 4, dim: int = 16, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = rng.normal(0, 10, (k, dim))
    return np.concatenate([c + rng.normal(0, 0.5, (n_per, dim)) for c in centres])


def test_a_linear_map_keeps_the_clusters_and_noise_does_not():
    raw = _blobs()
    rng = np.random.default_rng(1)
    projected = raw @ rng.normal(size=(16, 32))  # an injective linear map, like a projector's first layer
    unrelated = rng.normal(size=raw.shape)  # no relation to the raw tokens
    labels, scores = cluster_agreement(raw, {"projected": projected, "unrelated": unrelated}, k=4, seed=0)
    assert labels.shape == (len(raw),) and set(labels.tolist()) == {0, 1, 2, 3}
    assert scores["projected"] == pytest.approx(1.0)
    assert abs(scores["unrelated"]) < 0.1


def test_rows_must_be_the_same_entities():
    raw = _blobs()
    with pytest.raises(ValueError, match="serialised: 10 rows, but the raw tokens have 160"):
        cluster_agreement(raw, {"serialised": raw[:10]}, k=4)
    with pytest.raises(ValueError, match="k=8 needs an"):
        cluster_agreement(raw[:5], {}, k=8)


def _trained_policy(tmp_path, interface: str):
    samples = make_samples()
    cfg = tiny_sft_config(make_base_lm(tmp_path / "base"), interface=interface, max_steps=2)
    train_sft(samples, tmp_path / "sft", cfg, evaluate=False)
    return tmp_path / "sft" / "final", samples


def test_the_views_are_the_same_entities_and_the_untrained_reference_is_seeded(tmp_path):
    policy_dir, samples = _trained_policy(tmp_path, "soft")
    views = entity_representations(policy_dir, samples, max_entities=20, untrained_seed=3)
    assert set(views) == {"raw", "projected", "serialised", "projected_untrained"}
    n = min(20, sum(len(s.scene.kinds) for s in samples))
    assert all(len(v) == n for v in views.values())
    np.testing.assert_array_equal(views["raw"], np.concatenate([s.scene.embeddings for s in samples])[:n])
    again = entity_representations(policy_dir, samples, max_entities=20, untrained_seed=3)
    np.testing.assert_array_equal(views["projected_untrained"], again["projected_untrained"])
    other = entity_representations(policy_dir, samples, max_entities=20, untrained_seed=4)
    assert not np.array_equal(views["projected_untrained"], other["projected_untrained"])
    assert not np.allclose(views["projected"], views["projected_untrained"])  # training moved the projector
    assert "projected_untrained" not in entity_representations(policy_dir, samples, max_entities=20)


def test_a_policy_without_projector_is_refused(tmp_path):
    policy_dir, samples = _trained_policy(tmp_path, "text-hint")
    with pytest.raises(ValueError, match="no projector"):
        entity_representations(policy_dir, samples)
    with pytest.raises(ValueError, match="at least one SFT sample"):
        entity_representations(policy_dir, [])
