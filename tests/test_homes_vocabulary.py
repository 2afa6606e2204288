"""Vocabulary splits, room priors and meaning-derived appearance."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import spearmanr

from softnav.sim import appearance, vocabulary
from softnav.sim.mesh import FAMILY_BUILDERS


def test_goal_categories_per_split() -> None:
    assert len(vocabulary.goal_categories("val_seen")) == 42
    train = vocabulary.goal_categories("train")
    assert train[:42] == vocabulary.goal_categories("val_seen") and len(train) >= 42 + 250
    assert len(vocabulary.goal_categories("val_seen_synonyms")) == 38
    assert len(vocabulary.goal_categories("val_unseen")) == 33
    assert "armchair" in vocabulary.goal_categories("val_seen_synonyms")
    assert "refrigerator" in vocabulary.goal_categories("val_unseen")


def test_unknown_split_names_valid_ones() -> None:
    with pytest.raises(ValueError, match="val_seen_synonyms"):
        vocabulary.goal_categories("test")
    with pytest.raises(KeyError, match="unknown category"):
        vocabulary.category_prior("spaceship")


def test_priors_cover_every_name_and_put_things_where_they_belong() -> None:
    priors = vocabulary.category_priors()
    names = set(vocabulary.all_categories()) | set(vocabulary.train_only_categories())
    assert set(priors) == names and len(priors) == 113 + len(vocabulary.train_only_categories())
    for p in priors.values():
        assert p.rooms and set(p.rooms) <= set(vocabulary.ROOM_TYPES) and min(p.rooms.values()) > 0
        assert p.placement in vocabulary.PLACEMENTS
    top = {n: max(p.rooms, key=p.rooms.get) for n, p in priors.items()}
    assert top["stove"] == "kitchen" and top["toilet"] == "bathroom" and top["bed"] == "bedroom"
    assert top["couch"] == "living_room" and top["desk"] == "office" and top["dining table"] == "dining_room"


@pytest.mark.parametrize("split", vocabulary.SPLITS)
def test_every_on_top_category_has_a_support_in_its_split(split: str) -> None:
    names = vocabulary.home_categories(split)
    for n in names:
        p = vocabulary.category_prior(n)
        if p.placement != vocabulary.ON:
            continue
        hosts = [
            m
            for m in names
            if set(vocabulary.category_prior(m).holds) & set(p.on)
            and set(vocabulary.category_prior(m).rooms) & set(p.rooms)
        ]
        assert hosts, f"{n} has no support in {split} homes"


def test_appearance_json_matches_vocabulary_and_mesh() -> None:
    for n in vocabulary.category_priors():
        look = appearance.category_look(n)
        assert look.family in FAMILY_BUILDERS
        assert all(0 <= c <= 255 for c in look.color)
        real = vocabulary.category_prior(n).real_size
        assert all(s >= r - 1e-9 for s, r in zip(look.size, real, strict=True)), f"{n} shrank: {look.size} < {real}"


def test_armchair_resembles_chair_more_than_sink() -> None:
    assert appearance.name_cosine("armchair", "chair") > appearance.name_cosine("armchair", "sink")
    assert appearance.category_look("armchair").family == appearance.category_look("chair").family
    assert appearance.appearance_distance("armchair", "chair") < appearance.appearance_distance("armchair", "sink")
    assert appearance.appearance_distance("dining table", "table") < appearance.appearance_distance(
        "dining table", "toilet"
    )


def test_similar_names_look_similar_overall() -> None:
    names = vocabulary.all_categories()
    cos, dist = [], []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            cos.append(appearance.name_cosine(names[i], names[j]))
            dist.append(appearance.appearance_distance(names[i], names[j]))
    rho = spearmanr(cos, dist).statistic
    assert rho < -0.15, f"appearance distance should fall as name similarity rises (rho {rho:.3f})"


def test_every_category_is_visible_at_four_metres() -> None:
    """Largest side spans >= 30 px at 4 m in the 42 deg hfov, 360 px wide camera."""
    px_per_m = 360 / (2 * 4.0 * math.tan(math.radians(21)))
    for n in vocabulary.category_priors():
        assert max(appearance.category_look(n).size) * px_per_m >= 30, n


def test_instance_look_is_seeded_and_bounded() -> None:
    a = appearance.instance_look("couch", np.random.default_rng(3))
    b = appearance.instance_look("couch", np.random.default_rng(3))
    base = appearance.category_look("couch")
    assert a == b
    ratio = np.divide(a.size, base.size)
    assert np.all(np.abs(ratio - 1) <= appearance.SIZE_JITTER + 1e-3)
    assert np.abs(np.subtract(a.color, base.color)).max() < 40
