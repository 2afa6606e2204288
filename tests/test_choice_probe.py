"""The choice-decodability probe: on synthetic decisions with a known choice rule it recovers the
rule (a linear rule linearly, a nonlinear one only with the MLP, a rule on the decision's context
only with the context MLP), and finds nothing where the choice does not depend on the tokens."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _train_helpers import make_samples

from softnav.pipeline.choice_probe import ChoiceSet, choice_probe, choice_set, references, score_choices, spearman
from softnav.types import FRONTIER, OBJECT

DIM, ENTITIES = 16, 10


def _decisions(rng: np.random.Generator, n_homes: int, per_home: int, rule) -> ChoiceSet:
    """Decisions of ENTITIES Gaussian tokens (the last few padded away in some), target by `rule`."""
    n = n_homes * per_home
    tokens = rng.normal(size=(n, ENTITIES, DIM)).astype(np.float32)
    mask = np.ones((n, ENTITIES), bool)
    mask[::3, -2:] = False
    kinds = np.where(np.arange(ENTITIES) < 6, FRONTIER, OBJECT)[None].repeat(n, 0)
    target = np.array([rule(tokens[i][mask[i]], rng) for i in range(n)])
    scores = np.where(mask, rng.uniform(size=(n, ENTITIES)), np.nan)
    scores[np.arange(n), target] = 2.0  # the teacher's own scores put its choice first
    distance = np.where(mask, rng.uniform(0, 5, (n, ENTITIES)), np.inf)
    homes = np.repeat([f"home{h}" for h in range(n_homes)], per_home).astype(object)
    return ChoiceSet(tokens, mask, target, scores, np.where(mask, kinds, -1), distance, homes)


def _probe(rule, scorers, seed=0, steps=200):
    """Fit on 8 homes, score on 3 others, each of 60 decisions."""
    rng = np.random.default_rng(seed)
    fit, test = _decisions(rng, 8, 60, rule), _decisions(rng, 3, 60, rule)
    return choice_probe(fit, test, scorers, steps=steps), test


def test_linear_rule_is_recovered_by_the_linear_scorer() -> None:
    w = np.random.default_rng(9).normal(size=DIM)
    result, test = _probe(lambda t, rng: int(np.argmax(t @ w)), ("linear",))
    chance = references(test)["random_entity"]["top1"]
    assert chance < 0.12
    assert result["linear"]["top1"] > 0.8, result
    assert result["linear"]["n"] == 180 and result["linear"]["n_fit"] == 480


def test_nonlinear_rule_needs_the_mlp() -> None:
    """Choose the token nearest the origin in its first two dimensions: no linear score ranks that."""
    result, _ = _probe(lambda t, rng: int(np.argmin((t[:, :2] ** 2).sum(1))), ("linear", "mlp"))
    assert result["mlp"]["top1"] > 0.6, result
    assert result["mlp"]["top1"] > result["linear"]["top1"] + 0.3, result


def test_rule_on_the_decision_context_needs_the_context_scorer() -> None:
    """Which entity wins depends on the decision's mean token: a per-token score cannot know."""

    def rule(t: np.ndarray, rng) -> int:
        return int(np.argmax(t[:, 1]) if t[:, 0].mean() > 0 else np.argmin(t[:, 1]))

    result, _ = _probe(rule, ("mlp", "mlp_context"), steps=300)
    assert result["mlp_context"]["top1"] > result["mlp"]["top1"] + 0.15, result


def test_tokens_without_the_choice_score_at_chance() -> None:
    """The test that can fail: a target drawn at random is not found (top-1 near 1/ENTITIES)."""
    result, test = _probe(lambda t, rng: int(rng.integers(len(t))), ("linear", "mlp"))
    chance = references(test)["random_entity"]["top1"]
    for name in ("linear", "mlp"):
        assert abs(result[name]["top1"] - chance) < 0.08, result


def test_scores_against_the_teacher_scores() -> None:
    rng = np.random.default_rng(3)
    data = _decisions(rng, 2, 20, lambda t, rng: int(np.argmax(t[:, 0])))
    perfect = score_choices(np.where(data.mask, data.scores, -np.inf), data)
    assert perfect["top1"] == 1.0 and perfect["top3"] == 1.0
    assert perfect["top1_vs_teacher_score_argmax"] == 1.0
    assert perfect["spearman_vs_teacher_scores"] == pytest.approx(1.0)
    worst = score_choices(np.where(data.mask, -data.scores, -np.inf), data)
    assert worst["top1"] == 0.0 and worst["spearman_vs_teacher_scores"] == pytest.approx(-1.0)
    refs = references(data)
    assert refs["teacher_scores"]["top1"] == 1.0
    nearest = np.argmin(data.distance, axis=1)
    assert refs["nearest_entity"]["top1"] == pytest.approx(float((nearest == data.target).mean()))


def test_spearman_handles_ties_and_constants() -> None:
    assert spearman(np.array([1.0, 2.0, 3.0]), np.array([10.0, 20.0, 30.0])) == pytest.approx(1.0)
    assert spearman(np.array([1.0, 1.0, 2.0]), np.array([1.0, 1.0, 2.0])) == pytest.approx(1.0)
    assert np.isnan(spearman(np.array([1.0, 1.0]), np.array([1.0, 2.0])))


def test_choice_set_from_samples() -> None:
    samples = make_samples(n_scenes=2, per_scene=3)
    data = choice_set(samples)
    assert len(data) == 6 and data.mask.sum() == sum(len(s.scene.kinds) for s in samples)
    for i, s in enumerate(samples):
        k = len(s.scene.kinds)
        assert data.target[i] == s.target_index and not data.mask[i, k:].any()
        np.testing.assert_array_equal(data.tokens[i, :k], s.scene.embeddings)
        assert np.isnan(data.scores[i, 0]) == (s.scene.scores is None)
    projected = choice_set(samples, [np.ones((len(s.scene.kinds), 4), np.float32) for s in samples])
    assert projected.tokens.shape[-1] == 4
    samples[0].target_index = -1
    with pytest.raises(ValueError, match="no teacher target"):
        choice_set(samples)


def test_cli_runs_the_probe_on_a_pool_and_names_bad_input(tmp_path) -> None:
    from typer.testing import CliRunner

    from softnav.cli import app
    from softnav.teacher.sft_samples import SFTSampleWriter

    writer = SFTSampleWriter(tmp_path / "pool")
    for s in make_samples(n_scenes=5, per_scene=4):  # two decisions per episode, steps 0 and 1
        writer.add(s)
        if s.step % 2:
            writer.end_episode(s.episode_id)
    writer.close()
    out = tmp_path / "probe.json"
    result = CliRunner().invoke(
        app, ["choice-probe", "--samples", str(tmp_path / "pool"), "--out", str(out), "--set", "sft.val_fraction=0.3"]
    )
    assert result.exit_code == 0, result.output
    assert "scene tokens:" in result.output and "random_entity" in result.output
    data = json.loads(out.read_text())
    assert data["held_out_decisions"] == 8 and set(data["scene_tokens"]) == {"linear", "mlp", "mlp_context"}
    missing = CliRunner().invoke(app, ["choice-probe", "--samples", str(tmp_path / "nope")])
    assert missing.exit_code != 0 and "--samples" in missing.output and "not a directory" in missing.output
    bad = CliRunner().invoke(app, ["study-compare", str(tmp_path), str(tmp_path)])
    assert bad.exit_code != 0 and "rescore it" in bad.output
