"""C5's number: K-means agreement (adjusted Rand index) of a representation with the raw tokens."""

import numpy as np
import pytest

from softnav.evaluate.cluster_agreement import cluster_agreement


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
