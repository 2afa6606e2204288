"""The paper's C5 as a number: do entity tokens keep their structure through the projector?

The paper shows UMAP plots of raw scene tokens, of the same tokens through SoftNav's projector and
of Text-Hint's text-serialised entities, and reads off that the projected tokens keep the raw
tokens' clusters while text serialisation loses them. A plot is read by eye; this module gives
the number beside it: K-means (the same k and seed) on each representation, and the adjusted Rand
index (ARI) of each representation's clusters against the raw tokens' clusters. ARI is 1 for the
same partition (up to relabelling) and about 0 for an unrelated one.
"""

from __future__ import annotations

import numpy as np


def kmeans_labels(data: np.ndarray, k: int, seed: int) -> np.ndarray:
    """K-means cluster of each row (n_init 4, seeded)."""
    from sklearn.cluster import KMeans

    data = np.asarray(data, dtype=np.float64)
    if data.ndim != 2 or len(data) < k:
        raise ValueError(f"K-means with k={k} needs an (n >= {k}, d) array, got shape {data.shape}")
    return KMeans(n_clusters=k, n_init=4, random_state=seed).fit_predict(data)


def cluster_agreement(
    raw: np.ndarray, others: dict[str, np.ndarray], k: int = 8, seed: int = 0
) -> tuple[np.ndarray, dict[str, float]]:
    """The raw tokens' K-means labels, and each other representation's ARI against them.

    `others` maps a name to an (n, d') array whose rows are the same n entities as `raw`'s.
    """
    from sklearn.metrics import adjusted_rand_score

    reference = kmeans_labels(raw, k, seed)
    scores = {}
    for name, data in others.items():
        if len(data) != len(raw):
            raise ValueError(
                f"{name}: {len(data)} rows, but the raw tokens have {len(raw)}; they must be the same entities"
            )
        scores[name] = float(adjusted_rand_score(reference, kmeans_labels(data, k, seed)))
    return reference, scores
