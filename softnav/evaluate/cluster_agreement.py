"""The paper's C5 as a number: do entity tokens keep their structure through the projector?

The paper shows UMAP plots of raw scene tokens, of the same tokens through SoftNav's projector and
of Text-Hint's text-serialised entities, and reads off that the projected tokens keep the raw
tokens' clusters while text serialisation loses them. A plot is read by eye; this module gives
the number beside it: K-means (the same k and seed) on each representation, and the adjusted Rand
index (ARI) of each representation's clusters against the raw tokens' clusters. ARI is 1 for the
same partition (up to relabelling) and about 0 for an unrelated one.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from softnav.teacher.sft_samples import SFTSample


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


def entity_representations(
    policy_dir: str | Path, samples: Sequence[SFTSample], max_entities: int = 2000, untrained_seed: int | None = None
) -> dict[str, np.ndarray]:
    """The same entities three ways: raw scene tokens, through the policy's projector, and as text.

    `policy_dir` is a trained soft-interface policy (`policy/final`). The text form is Text-Hint's
    entity line (kind and episode-frame coordinate), embedded as the mean of its tokens' input
    embeddings in the policy's LM: what the LM reads for that entity before any attention. With
    `untrained_seed`, also "projected_untrained": a freshly initialised projector of the same shape
    (that seed), the reference for what training changed.
    """
    import torch

    from softnav.geometry import format_coordinate
    from softnav.policy.policy import SoftNavPolicy
    from softnav.policy.projector import Projector
    from softnav.types import FRONTIER

    if not samples:
        raise ValueError("entity_representations needs at least one SFT sample")
    raw = np.concatenate([np.asarray(s.scene.embeddings) for s in samples])[:max_entities]
    texts = [
        f"{'frontier' if k == FRONTIER else 'object'}: {format_coordinate(*s.frame.to_episode(p))}"
        for s in samples for k, p in zip(s.scene.kinds, s.scene.positions, strict=True)
    ][: len(raw)]  # fmt: skip
    policy = SoftNavPolicy.from_pretrained(policy_dir)
    if policy.projector is None:
        raise ValueError(f"{policy_dir}: a policy of the soft interface is needed (it has no projector)")
    with torch.no_grad():
        projected = policy.projector(torch.as_tensor(raw, dtype=torch.float32)).float().numpy()
        table = policy.lm.get_input_embeddings().weight
        serialised = np.stack([table[policy.tokenizer(t)["input_ids"]].mean(0).float().numpy() for t in texts])
        views = {"raw": raw, "projected": projected, "serialised": serialised}
        if untrained_seed is not None:
            torch.manual_seed(untrained_seed)
            fresh = Projector(policy.projector.in_dim, policy.projector.out_dim, policy.projector.kind)
            views["projected_untrained"] = fresh(torch.as_tensor(raw, dtype=torch.float32)).numpy()
    return views
