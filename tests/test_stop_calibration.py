"""The stop rule for goal names outside training: the threshold choice, its decision set, its use."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_agents_3d_policy import _encoder, _view, text  # noqa: F401  (module fixture)
from test_encoders_synthetic import write_synthetic

from softnav.encoders.scene import CALIBRATION_NAME, NovelNameStop, SceneEncoder
from softnav.encoders.text import TextEncoder
from softnav.policy.agents import EncoderRecogniser, StopRule, ThreeDPolicyAgent, novel_goal_probs, read_heads
from softnav.teacher.decision_lists import load_decision_lists
from softnav.train.stop_calibration import choose_stop_thresholds, novel_goal_decisions
from softnav.types import FRONTIER, OBJECT


def test_stop_thresholds_known_answer() -> None:
    """Six decisions; the goal is in view in the first three, and it is the best object in the first
    two. The best F1 (2/3) stops at the first three only (decision threshold 0.5 or 0.75: the sixth
    falls to grounding 0.2 or 0.3); ties go to the larger pair."""
    logits = np.array([1.0, 2.0, 3.0, 0.5, -1.0, 2.5])
    probs = np.array([0.3, 0.4, 0.9, 0.8, 0.9, 0.1])
    hit = np.array([True, True, False, False, False, False])
    in_view = np.array([True, True, True, False, False, False])
    out = choose_stop_thresholds(logits, probs, hit, in_view, np.ones(6), beta=1.0,
                                 decision_candidates=np.array([-2.0, 0.5, 0.75, 1.5]),
                                 grounding_candidates=np.array([0.1, 0.2, 0.3, 0.5]))  # fmt: skip
    assert (out["decision_threshold"], out["grounding_threshold"]) == (0.75, 0.3)
    assert out["precision"] == pytest.approx(2 / 3) and out["recall"] == pytest.approx(2 / 3)
    # weights enter both counts: stops at decisions 0-4, the first three weighing 3 each
    weights = np.array([3, 3, 3, 1, 1, 1.0])
    one = {"decision_candidates": np.array([-2.0]), "grounding_candidates": np.array([0.3])}
    weighted = choose_stop_thresholds(logits, probs, hit, in_view, weights, beta=1.0, **one)
    assert weighted["precision"] == pytest.approx(6 / 11) and weighted["recall"] == pytest.approx(2 / 3)
    none = np.zeros(6, dtype=bool)
    with pytest.raises(ValueError, match="decisions with the goal in view"):
        choose_stop_thresholds(logits, probs, none, none, np.ones(6), beta=1.0)
    with pytest.raises(ValueError, match="needs the goal in view"):
        choose_stop_thresholds(logits, probs, ~in_view, in_view, np.ones(6), beta=1.0)
    with pytest.raises(ValueError, match="matching 1-D"):
        choose_stop_thresholds(logits, probs[:3], hit, in_view, np.ones(6), beta=1.0)


def test_novel_goal_decisions_relabel_with_names_outside_training(tmp_path) -> None:
    write_synthetic(tmp_path, n_scenes=2, decisions_per_scene=8, seed=3)
    records = load_decision_lists(tmp_path).records
    train_vocab = ["chair", "bed", "toilet", "sink"]  # "sofa" and "plant" are outside training
    out, weights = novel_goal_decisions(records, train_vocab, seed=0)
    real = [r for r in out if "relabelled_from" not in r.extra]
    assert real == [r for r in records if r.category not in train_vocab]
    relabelled = [r for r in out if "relabelled_from" in r.extra]
    assert relabelled and all(r.category in ("sofa", "plant") and r.instruction == r.category for r in relabelled)
    for r in relabelled:  # a goal to stop at is in view; a goal to explore for is not
        assert r.is_object_decision == (r.category in r.object_categories)
        assert (r.target_object >= 0) == r.is_object_decision and r.best_frontier == -1
    in_view = np.array([r.category in r.object_categories or r.target_object >= 0 for r in out])
    share = np.mean([r.category in r.object_categories or r.target_object >= 0 for r in records])
    assert weights[in_view].sum() / weights.sum() == pytest.approx(share)  # in-view decisions weigh their share


def test_stop_rule_uses_the_novel_pair_only_for_names_outside_training(text: TextEncoder, tmp_path) -> None:  # noqa: F811
    encoder = _encoder(text, decision_bias=20.0)  # vocabulary: chair, table, ...
    view = _view(3, 5)  # instruction "chair"
    heads = read_heads(encoder, view)
    top = float(heads.grounding_probs.max())
    rule = StopRule(min_grounding=min(1.0, top + 1e-3))  # a trained name's rule rejects the best object
    novel = dataclasses.replace(view, instruction="armchair")
    encoder.novel_name_stop = NovelNameStop(-1e3, 0.0)  # a novel name's rule that accepts any object
    assert ThreeDPolicyAgent(encoder, rule).decide(view).kind == FRONTIER  # "chair" is a trained name
    assert EncoderRecogniser(encoder, rule).find_goal(view) is None
    assert ThreeDPolicyAgent(encoder, rule).decide(novel).kind == OBJECT
    assert EncoderRecogniser(encoder, rule).find_goal(novel) is not None
    encoder.novel_name_stop = NovelNameStop(1e3, 0.0)  # its decision threshold applies as well
    assert ThreeDPolicyAgent(encoder, StopRule(0.0)).decide(novel).kind == FRONTIER
    assert ThreeDPolicyAgent(encoder, StopRule(0.0)).decide(view).kind == OBJECT  # a trained name: unchanged
    encoder.novel_name_stop = None  # an encoder without it: one rule for every name
    assert ThreeDPolicyAgent(encoder, rule).decide(novel).kind == FRONTIER

    # the naming head: with a weight, an object the open-vocabulary head names the instruction wins
    encoder.novel_name_stop = NovelNameStop(-1e3, 0.0, naming_weight=1.0)
    heads = read_heads(encoder, novel, naming=True)
    fused = novel_goal_probs(heads.grounding_probs, heads.naming_probs, 1.0)
    np.testing.assert_allclose(fused, heads.grounding_probs * heads.naming_probs
                               / (1 - heads.grounding_probs + heads.grounding_probs * heads.naming_probs))  # fmt: skip
    chosen = ThreeDPolicyAgent(encoder, rule).decide(novel)
    assert chosen.kind == OBJECT and chosen.entity_id == novel.objects[int(np.argmax(fused))].object_id
    np.testing.assert_array_equal(novel_goal_probs(heads.grounding_probs, None, 0.0), heads.grounding_probs)
    with pytest.raises(ValueError, match="naming probabilities"):
        novel_goal_probs(heads.grounding_probs, None, 1.0)

    encoder.novel_name_stop = NovelNameStop(0.25, 0.125, 2.0)
    encoder.save_pretrained(tmp_path / "enc")
    assert SceneEncoder.from_pretrained(tmp_path / "enc", text).novel_name_stop == NovelNameStop(0.25, 0.125, 2.0)
    path = tmp_path / "enc" / CALIBRATION_NAME
    path.write_text('{"decision_threshold": 0, "novel_name_decision_threshold": 1}')
    with pytest.raises(ValueError, match=r"expected novel_name_decision_threshold, .* as finite numbers"):
        SceneEncoder.from_pretrained(tmp_path / "enc", text)
    path.write_text('{"decision_threshold": 0, "novel_name_decision_threshold": 1, "novel_name_grounding_threshold": 2,'
                    ' "novel_name_naming_weight": 0}')  # fmt: skip
    with pytest.raises(ValueError, match="must be a probability"):
        SceneEncoder.from_pretrained(tmp_path / "enc", text)
