"""The training vocabulary: hundreds of names, none an evaluation-only name or a near-duplicate of one.

The rule (`vocabulary.near_duplicate_reasons`) is checked here for every training-only name with
the text encoder's own embeddings, and every train home of the benchmark's seeds is checked for
evaluation-only names. The benchmark's identity carries the vocabulary's digest, so a changed
vocabulary is a new benchmark.
"""

from __future__ import annotations

import pytest

from softnav.config import load_config
from softnav.sim import benchmark, vocabulary
from softnav.sim.benchmark import _home_seed, scene_ids
from softnav.sim.homes import generate_home


@pytest.fixture(scope="module")
def cosines() -> dict[str, dict[str, float]]:
    """MiniLM cosine of every training-only name with every evaluation-only name."""
    from softnav.encoders.text import TextEncoder

    encoder = TextEncoder()
    train, held = vocabulary.train_only_categories(), vocabulary.evaluation_only_categories()
    sims = encoder.encode(train) @ encoder.encode(held).T
    return {name: {other: float(sims[i, j]) for j, other in enumerate(held)} for i, name in enumerate(train)}


def test_hundreds_of_training_names() -> None:
    train = vocabulary.goal_categories("train")
    assert len(train) == len(set(train)) >= 300
    assert set(vocabulary.goal_categories("val_seen")) <= set(train)
    assert not set(train) & set(vocabulary.evaluation_only_categories())


def test_the_rule_holds_for_every_training_name(cosines: dict[str, dict[str, float]]) -> None:
    assert set(cosines) == set(vocabulary.train_only_categories())
    bad = {n: r for n, c in cosines.items() if (r := vocabulary.near_duplicate_reasons(n, c))}
    assert not bad, f"near-duplicates of evaluation-only names furnish train homes: {bad}"
    closest = max(max(c.values()) for c in cosines.values())
    assert closest < vocabulary.NEAR_DUPLICATE_COSINE


def test_the_rule_catches_near_duplicates() -> None:
    """The rule, fed with cosines, rejects each kind of near-duplicate and passes a distinct name."""
    low = dict.fromkeys(vocabulary.evaluation_only_categories(), 0.1)
    assert vocabulary.near_duplicate_reasons("toaster", low) == []
    assert vocabulary.near_duplicate_reasons("office chair", {**low, "desk chair": 0.896})
    assert any("words" in r for r in vocabulary.near_duplicate_reasons("floor lamp", low))  # contains "lamp"
    assert any("words" in r for r in vocabulary.near_duplicate_reasons("books", low))  # plural of "book"
    assert any("words" in r for r in vocabulary.near_duplicate_reasons("chest", low))  # inside "chest drawer"
    assert any("synonym" in r for r in vocabulary.near_duplicate_reasons("bedside table", low))
    assert vocabulary.near_duplicate_reasons("mirror", low) == ["is an evaluation name", "shares the words of 'mirror'"]
    with pytest.raises(KeyError, match="no cosine"):
        vocabulary.near_duplicate_reasons("toaster", {})


def test_no_train_home_holds_an_evaluation_only_name() -> None:
    """Every train home of the tiny preset's seed-0 benchmark, furnished exactly as `softnav
    generate` furnishes it (the same seeds and config)."""
    forbidden = set(vocabulary.evaluation_only_categories())
    allowed = set(vocabulary.goal_categories("train"))
    cfg = load_config("tiny")
    seen_training_only = set()
    for index, scene_id in enumerate(scene_ids(cfg, "train")):
        home = generate_home(scene_id, "train", _home_seed(cfg.seed, "train", index), cfg.homes)
        names = set(home.categories())
        assert names <= allowed and not names & forbidden, f"{scene_id}: {sorted(names & forbidden)}"
        seen_training_only |= names - set(vocabulary.goal_categories("val_seen"))
    assert len(seen_training_only) >= 200, "train homes should hold most training-only names"


def test_evaluation_splits_keep_their_vocabularies() -> None:
    raw = {s: vocabulary.goal_categories(s) for s in ("val_seen", "val_seen_synonyms", "val_unseen")}
    assert [len(v) for v in raw.values()] == [42, 38, 33]
    assert vocabulary.home_categories("val_unseen") == [*raw["val_unseen"], *raw["val_seen"]]


def test_benchmark_identity_follows_the_vocabulary(monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = load_config("tiny")
    before = benchmark.default_data_dir(cfg)
    assert benchmark._identity(cfg)["vocabulary"] == vocabulary.vocabulary_digest()
    monkeypatch.setattr(vocabulary, "_train_table", lambda: "toaster | kit 5 | on | 0.3 0.18 0.2 | on=surface\n")
    monkeypatch.setattr(benchmark, "vocabulary_digest", vocabulary.vocabulary_digest)
    assert benchmark.default_data_dir(cfg) != before
