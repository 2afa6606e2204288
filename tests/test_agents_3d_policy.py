"""The 3d-policy agent and the encoder recogniser: MTU3D's rule, the threshold, one real episode."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from test_encoders_synthetic import SMALL_FEATURES, make_frontier, make_object

from softnav.encoders.config import SceneEncoderConfig
from softnav.encoders.scene import SceneEncoder
from softnav.encoders.text import TextEncoder
from softnav.evaluate.agents import AgentError, build_agent, check_agent
from softnav.evaluate.tables import agent_label
from softnav.geometry import EpisodeFrame
from softnav.mapping.config import MappingConfig
from softnav.mapping.occupancy import OccupancyMap
from softnav.policy.agents import (
    EncoderRecogniser,
    StopRule,
    ThreeDPolicyAgent,
    load_frozen_encoder,
    read_heads,
)
from softnav.policy.baselines import FrontierAgent, frontier_distances
from softnav.policy.decision import eligible_frontiers
from softnav.policy.protocol import AgentView, MapState, run_decision_agent
from softnav.policy.scene_encoding import view_features
from softnav.sim.benchmark import load_episodes
from softnav.sim.env import NavEnv, SceneStore
from softnav.types import FRONTIER, OBJECT, Pose

SMALL = SceneEncoderConfig(
    embed_dim=32, num_layers=1, num_heads=2, point_hidden=16, crop_hidden=8, features=SMALL_FEATURES
)
POSE = Pose((0.0, 0.0, 0.0), 0.3)


@pytest.fixture(scope="module")
def text() -> TextEncoder:
    return TextEncoder()


MTU3D_RULE = StopRule(min_grounding=0.0, min_naming=0.0, exhausted="rescue")
CATEGORIES = ["chair", "table", "sink", "bed", "lamp", "sofa"]


def _encoder(text: TextEncoder, decision_bias: float | None = None) -> SceneEncoder:
    model = SceneEncoder(SMALL, text)
    model.vocabulary = list(CATEGORIES)
    if decision_bias is not None:  # force the decision head's verdict
        with torch.no_grad():
            model.decision_head[2].bias.fill_(decision_bias)
    return model


def _view(n_frontiers: int, n_objects: int) -> AgentView:
    rng = np.random.default_rng(3)
    mapping = MappingConfig(size_cells=160, resolution=0.1)
    state = MapState(mapping, np.asarray(POSE.position), floor_y=0.0)
    occupancy: OccupancyMap = state.occupancy
    return AgentView(
        step=12, decision_index=0, instruction="chair", position=np.asarray(POSE.position), yaw=POSE.yaw,
        frame=EpisodeFrame(POSE.position, POSE.yaw), occupancy=occupancy,
        frontiers=[make_frontier(rng, 7 + i, POSE, float(i + 1)) for i in range(n_frontiers)],
        objects=[make_object(rng, i, i % 6, POSE) for i in range(n_objects)], recent_frames=[],
    )  # fmt: skip


def test_policy_follows_mtu3d_rule(text: TextEncoder) -> None:
    view = _view(4, 5)
    goes = ThreeDPolicyAgent(_encoder(text, decision_bias=20.0), MTU3D_RULE)
    decision = goes.decide(view)
    best = int(np.argmax(goes.last_readout.grounding_probs))
    assert decision.kind == OBJECT and decision.stop_at_target and decision.entity_id == view.objects[best].object_id
    explores = ThreeDPolicyAgent(_encoder(text, decision_bias=-20.0), MTU3D_RULE)
    decision = explores.decide(view)
    best = int(np.argmax(explores.last_readout.frontier_logits))
    assert decision.kind == FRONTIER and not decision.stop_at_target
    assert decision.entity_id == view.frontiers[best].frontier_id
    np.testing.assert_allclose(decision.target, view.frontiers[best].waypoint)
    assert explores.decide(_view(0, 0)).rescue and explores.last_readout is None
    assert explores.decide(_view(0, 3)).rescue  # nothing is the goal and nothing is left to explore


def test_policy_explores_past_an_object_the_stop_rule_rejects(text: TextEncoder) -> None:
    view = _view(4, 5)
    encoder = _encoder(text, decision_bias=20.0)  # the decision head says "object"
    heads = read_heads(encoder, view, naming=True)
    best = int(np.argmax(heads.grounding_probs))
    top, named = float(heads.grounding_probs[best]), float(heads.naming_probs[best])
    assert 0.0 < named < 1.0 and heads.naming_probs.shape == heads.grounding_probs.shape
    stops = ThreeDPolicyAgent(encoder, StopRule(top - 1e-6, named - 1e-6)).decide(view)
    assert stops.kind == OBJECT and stops.stop_at_target and stops.entity_id == view.objects[best].object_id
    for rule in (StopRule(min(1.0, top + 1e-6), 0.0), StopRule(0.0, min(1.0, named + 1e-6))):
        agent = ThreeDPolicyAgent(encoder, rule)
        explores = agent.decide(view)
        assert explores.kind == FRONTIER and not explores.stop_at_target
        assert explores.entity_id == view.frontiers[int(np.argmax(agent.last_readout.frontier_logits))].frontier_id
    for bad in ({"min_grounding": -0.1}, {"min_naming": 1.5}, {"min_grounding": "high"}):
        with pytest.raises(ValueError, match="expected a probability"):
            StopRule(**bad)  # type: ignore[arg-type]


def test_naming_ranks_a_new_name_against_every_training_name(text: TextEncoder) -> None:
    view = _view(2, 4)
    encoder = _encoder(text)
    _, out = encoder.encode_features(view_features(view, encoder.cfg.features), "chair")
    logits = encoder.open_vocab_logits(out, text.encode(CATEGORIES))
    torch.testing.assert_close(encoder.naming_probs(out, "chair"), torch.softmax(logits, -1)[..., 0])
    logits = encoder.open_vocab_logits(out, text.encode([*CATEGORIES, "armchair"]))
    torch.testing.assert_close(encoder.naming_probs(out, "armchair"), torch.softmax(logits, -1)[..., -1])
    encoder.vocabulary = []
    with pytest.raises(ValueError, match="no training vocabulary"):
        encoder.naming_probs(out, "chair")
    with pytest.raises(ValueError, match=r"vocabulary\.json"):
        ThreeDPolicyAgent(encoder, StopRule(min_naming=0.5))  # naming needs the names it was trained on


def test_an_exhausted_home_sends_the_agent_to_the_best_scoring_object(text: TextEncoder) -> None:
    """No frontier, objects none of which passes the stop rule: best-object goes to the object of
    highest goal probability and stops there (3d-policy and encoder recogniser alike); rescue rescues."""
    view = _view(0, 5)
    for bias in (20.0, -20.0):  # the decision head says "object" under a too-high threshold, or "frontier"
        encoder = _encoder(text, decision_bias=bias)
        heads = read_heads(encoder, view)
        best = int(np.argmax(heads.grounding_probs))
        assert np.sum(heads.grounding_probs == heads.grounding_probs[best]) == 1  # one best object
        strict = min(1.0, float(heads.grounding_probs[best]) + 1e-6)
        assert StopRule(strict, 0.0).goal_index(encoder, heads, view.instruction) is None  # sub-threshold
        decision = ThreeDPolicyAgent(encoder, StopRule(strict, 0.0, "best-object")).decide(view)
        assert decision.kind == OBJECT and decision.stop_at_target and not decision.rescue
        assert decision.entity_id == view.objects[best].object_id
        np.testing.assert_allclose(decision.target[[0, 2]], view.objects[best].center[[0, 2]])
        assert ThreeDPolicyAgent(encoder, StopRule(strict, 0.0, "rescue")).decide(view).rescue
        assert EncoderRecogniser(encoder, StopRule(strict, 0.0)).find_goal(view) is view.objects[best]
        assert EncoderRecogniser(encoder, StopRule(strict, 0.0, "rescue")).find_goal(view) is None
        frontier_agent = FrontierAgent("nearest", EncoderRecogniser(encoder, StopRule(strict, 0.0)), seed=0)
        decision = frontier_agent.decide(view)
        assert (
            decision.kind == OBJECT and decision.stop_at_target and decision.entity_id == view.objects[best].object_id
        )
        rescuer = FrontierAgent("nearest", EncoderRecogniser(encoder, StopRule(strict, 0.0, "rescue")), seed=0)
        assert rescuer.decide(view).rescue
    # a frontier left: explore it, as before; nothing at all: rescue under either setting
    explores = ThreeDPolicyAgent(_encoder(text, decision_bias=-20.0), StopRule(1.0, 0.0)).decide(_view(2, 5))
    assert explores.kind == FRONTIER
    assert EncoderRecogniser(_encoder(text, decision_bias=-20.0), StopRule(1.0, 0.0)).find_goal(_view(2, 5)) is None
    assert ThreeDPolicyAgent(_encoder(text), StopRule(1.0, 0.0)).decide(_view(0, 0)).rescue
    with pytest.raises(ValueError, match="exhausted 'explore': expected one of best-object, rescue"):
        StopRule(exhausted="explore")


def test_a_budget_down_to_the_reserve_sends_the_agent_to_the_best_scoring_object(text: TextEncoder) -> None:
    """Frontiers left, no object accepted: with `reserve_steps` steps or fewer left the agents take
    the best-object choice (3d-policy, encoder recogniser); above the reserve, with the reserve off,
    with a budget not known (a robot's) or under `rescue`, they explore on."""
    encoder = _encoder(text, decision_bias=-20.0)  # the decision head says "frontier": nothing is accepted
    view = _view(3, 5)
    best = int(np.argmax(read_heads(encoder, view).grounding_probs))
    for steps_left, reserve, exhausted, takes_object in (
        (60, 60, "best-object", True),
        (10, 60, "best-object", True),
        (61, 60, "best-object", False),
        (10, 0, "best-object", False),
        (None, 60, "best-object", False),
        (10, 60, "rescue", False),
    ):
        budget_view = dataclasses.replace(view, steps_left=steps_left)
        rule = StopRule(1.0, 0.0, exhausted, reserve_steps=reserve)
        decision = ThreeDPolicyAgent(encoder, rule).decide(budget_view)
        found = EncoderRecogniser(encoder, rule).find_goal(budget_view)
        if takes_object:
            assert decision.kind == OBJECT and decision.stop_at_target and not decision.rescue
            assert decision.entity_id == view.objects[best].object_id and found is view.objects[best]
        else:
            assert decision.kind == FRONTIER and not decision.stop_at_target and found is None
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match=r"reserve_steps .*: expected a whole number of steps >= 0"):
            StopRule(reserve_steps=bad)  # type: ignore[arg-type]


def test_the_reserve_is_read_from_eval_and_named_in_lines_only_when_set() -> None:
    from softnav.config import Config
    from softnav.policy.agents import stop_rule

    cfg = Config()
    assert stop_rule(cfg.eval).reserve_steps == 0
    before = cfg.digest()
    cfg.eval.reserve_steps = 80
    assert stop_rule(cfg.eval).reserve_steps == 80 and cfg.digest() != before  # a run with it is another run
    record = {"agent": "3d-policy", "extra": {"recogniser": "encoder-heads", "recogniser_threshold": 0.5,
                                             "naming_threshold": 0.0, "exhausted": "best-object"}}  # fmt: skip
    assert "reserve_steps" not in agent_label(record)
    record["extra"]["reserve_steps"] = 80
    assert "reserve_steps=80" in agent_label(record)


def test_recogniser_follows_the_same_stop_rule(text: TextEncoder) -> None:
    view = _view(3, 6)
    encoder = _encoder(text, decision_bias=20.0)
    top = float(read_heads(encoder, view).grounding_probs.max())
    found = EncoderRecogniser(encoder, StopRule(top - 1e-6, 0.0)).find_goal(view)
    assert found is not None and found is view.objects[int(np.argmax(read_heads(encoder, view).grounding_probs))]
    assert EncoderRecogniser(encoder, StopRule(min(1.0, top + 1e-6), 0.0)).find_goal(view) is None
    heads = read_heads(encoder, view, naming=True)
    named = float(heads.naming_probs[int(np.argmax(heads.grounding_probs))])
    assert EncoderRecogniser(encoder, StopRule(0.0, min(1.0, named + 1e-6))).find_goal(view) is None
    # the decision head must agree as well: "frontier" means no goal, whatever the thresholds
    assert EncoderRecogniser(_encoder(text, decision_bias=-20.0), MTU3D_RULE).find_goal(view) is None
    assert EncoderRecogniser(encoder, MTU3D_RULE).find_goal(_view(2, 0)) is None


def test_policy_runs_an_episode_encoding_once_per_decision(micro_benchmark, text: TextEncoder) -> None:
    cfg, data_dir = micro_benchmark
    encoder = SceneEncoder(dataclasses.replace(SMALL, features=cfg.scene_encoder.features), text)
    calls = []
    original = encoder.encode_features
    encoder.encode_features = lambda *a, **k: calls.append(1) or original(*a, **k)  # type: ignore[method-assign]
    agent = ThreeDPolicyAgent(encoder, MTU3D_RULE)
    budgets = []  # what each decision's view says of the step budget
    decide = agent.decide
    agent.decide = lambda view: budgets.append((view.step, view.steps_left)) or decide(view)  # type: ignore[method-assign]
    assert not any(p.requires_grad for p in encoder.parameters()) and not encoder.training
    env = NavEnv(cfg.sim, SceneStore(data_dir / "homes", cfg.sim))
    episode = load_episodes(data_dir, "val_seen")[0]
    protocol = dataclasses.replace(cfg.protocol, max_decisions=3)
    counters, trace = run_decision_agent(env, agent, episode, protocol, cfg.mapping, cfg.sim.camera_height)
    assert 1 <= counters["decisions"] <= 3 and len(trace.targets) == counters["decisions"]
    assert len(calls) == sum(not d.rescue for d in trace.targets)
    assert budgets and all(step + left == cfg.sim.max_steps for step, left in budgets)  # one sub-task: its steps
    metrics = env.get_metrics()
    assert 0.0 <= metrics["spl"] <= metrics["success"] <= 1.0


def test_eval_registry_builds_frozen_encoder_agents(micro_benchmark, tmp_path, text: TextEncoder) -> None:
    cfg, _ = micro_benchmark
    SceneEncoder(SMALL, text).save_pretrained(tmp_path / "run" / "encoder")
    run = str(tmp_path / "run")
    built = build_agent("3d-policy", None, cfg, seed=0, checkpoint=run)
    assert built.agent.name == "3d-policy" and not built.steps_itself
    expected = {
        "recogniser_threshold": 0.5,
        "naming_threshold": 0.0,
        "exhausted": "best-object",
        "frontier_distance_weight": 0.0,
        "checkpoint": run,
        "precision": str(cfg.compute_dtype("cpu")).removeprefix("torch."),  # as resolved here, per line
    }
    assert built.extra == {"recogniser": "encoder-heads", **expected}
    naming = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, naming_threshold=0.5))
    with pytest.raises(AgentError, match="naming_threshold=0"):  # saved without a vocabulary
        build_agent("3d-policy", None, naming, seed=0, checkpoint=run)
    _encoder(text).save_pretrained(tmp_path / "run" / "encoder")
    assert load_frozen_encoder(run).vocabulary == sorted(CATEGORIES)
    assert build_agent("3d-policy", None, naming, seed=0, checkpoint=run).agent.stop_rule.min_naming == 0.5
    assert not built.agent.encoder.training and not any(p.requires_grad for p in built.agent.encoder.parameters())
    assert load_frozen_encoder(tmp_path / "run" / "encoder").cfg.embed_dim == SMALL.embed_dim
    enc_cfg = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, recogniser="encoder"))
    frontier = build_agent("nearest-frontier", None, enc_cfg, seed=0, checkpoint=run)
    assert isinstance(frontier.agent.recognise, EncoderRecogniser)
    assert frontier.extra["recogniser"] == "encoder" and frontier.extra["recogniser_threshold"] == 0.5
    assert build_agent("nearest-frontier", None, cfg, seed=0).extra == {"recogniser": "ground-truth"}
    with pytest.raises(AgentError, match="needs --checkpoint"):
        check_agent("3d-policy", None)
    with pytest.raises(AgentError, match="no scene encoder"):
        check_agent("3d-policy", str(tmp_path))
    with pytest.raises(AgentError, match="recogniser=encoder needs"):
        check_agent("nearest-frontier", None, enc_cfg)
    bad = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, recogniser="oracle"))
    with pytest.raises(AgentError, match="expected one of"):
        check_agent("nearest-frontier", None, bad)
    weighted = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, frontier_distance_weight=0.5))
    assert build_agent("3d-policy", None, weighted, seed=0, checkpoint=run).agent.distance_weight == 0.5
    rescue = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, exhausted="rescue"))
    assert build_agent("3d-policy", None, rescue, seed=0, checkpoint=run).agent.stop_rule.exhausted == "rescue"
    assert build_agent("3d-policy", None, rescue, seed=0, checkpoint=run).extra["exhausted"] == "rescue"
    odd = dataclasses.replace(enc_cfg, eval=dataclasses.replace(enc_cfg.eval, exhausted="explore"))
    for agent_name in ("3d-policy", "nearest-frontier"):
        with pytest.raises(AgentError, match=r"eval\.exhausted 'explore': expected one of best-object, rescue"):
            check_agent(agent_name, run, odd)
    negative = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, frontier_distance_weight=-1.0))
    with pytest.raises(AgentError, match=r"frontier_distance_weight -1\.0: expected a number >= 0"):
        build_agent("3d-policy", None, negative, seed=0, checkpoint=run)


def test_frontier_distance_weight_runs_from_mtu3d_argmax_to_nearest_frontier(text: TextEncoder) -> None:
    """0 is the frontier head's argmax; a weight that swamps the logits is nearest-frontier's choice."""
    view = _view(4, 0)  # frontier i lies i + 1 m away
    encoder = _encoder(text, decision_bias=-20.0)
    heads = read_heads(encoder, view)
    assert ThreeDPolicyAgent(encoder, MTU3D_RULE).choose_frontier(heads, view) == int(np.argmax(heads.frontier_logits))
    metres = [float(np.linalg.norm(f.waypoint - view.position)) for f in view.frontiers]
    spread = float(np.ptp(heads.frontier_logits))
    nearest = ThreeDPolicyAgent(encoder, MTU3D_RULE, distance_weight=10 * spread + 1).choose_frontier(heads, view)
    assert nearest == int(np.argmin(metres))
    # a frontier 1 m further wins only if its logit is ahead by more than the weight
    pair = heads.frontier_logits[[0, 1]]
    gap_per_metre = float(pair[1] - pair[0]) / (metres[1] - metres[0])
    for weight in (max(gap_per_metre, 0) * 0.5, max(gap_per_metre, 0) * 2 + 1e-3):
        agent = ThreeDPolicyAgent(encoder, MTU3D_RULE, distance_weight=weight)
        scores = heads.frontier_logits - weight * np.asarray(metres)
        assert agent.choose_frontier(heads, view) == int(np.argmax(scores))
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="expected a number >= 0"):
            ThreeDPolicyAgent(encoder, MTU3D_RULE, distance_weight=bad)


class _NoGoal:
    """A recogniser that never finds the goal, so that every decision is the frontier choice."""

    def reset(self, episode) -> None: ...

    def find_goal(self, view):
        return None


def test_best_frontier_takes_the_shortest_geodesic_and_needs_one() -> None:
    view = _view(4, 0)
    straight = frontier_distances(view)
    farthest = int(np.argmax(straight))  # the geodesic's best is the straight line's worst
    geodesics = {f.waypoint.tobytes(): 1.0 if i == farthest else 5.0 + i for i, f in enumerate(view.frontiers)}
    best = FrontierAgent("best", _NoGoal(), seed=0, geodesic=lambda point: geodesics[np.asarray(point).tobytes()])
    assert best.decide(view).entity_id == view.frontiers[farthest].frontier_id
    nearest = FrontierAgent("nearest", _NoGoal(), seed=0).decide(view)
    assert (
        nearest.entity_id
        == view.frontiers[int(np.argmin(straight))].frontier_id
        != view.frontiers[farthest].frontier_id
    )
    held = FrontierAgent("best", _NoGoal(), seed=0, geodesic=best.geodesic, eligible=lambda v: np.arange(4) != farthest)
    second = min((i for i in range(4) if i != farthest), key=lambda i: geodesics[view.frontiers[i].waypoint.tobytes()])
    assert held.decide(view).entity_id == view.frontiers[second].frontier_id  # the best the guardrail allows
    only_nearest = lambda v: np.arange(4) == int(np.argmin(straight))  # noqa: E731
    randomly = FrontierAgent("random", _NoGoal(), seed=0, eligible=only_nearest)
    assert {randomly.decide(view).entity_id for _ in range(5)} == {nearest.entity_id}
    with pytest.raises(ValueError, match="needs a geodesic"):
        FrontierAgent("best", _NoGoal(), seed=0)
    with pytest.raises(ValueError, match="needs a geodesic"):
        FrontierAgent("nearest", _NoGoal(), seed=0, geodesic=lambda point: 0.0)
    with pytest.raises(ValueError, match="expected one of nearest, random, best"):
        FrontierAgent("farthest", _NoGoal(), seed=0)


def test_best_frontier_agent_reads_the_environments_geodesic(tmp_path) -> None:
    from softnav.config import load_config

    class _Env:
        def privileged_geodesic(self, position, goals=None) -> float:
            return float(np.linalg.norm(position))

    env = _Env()
    built = build_agent("best-frontier", env, load_config("micro"), seed=0)
    assert built.agent.choice == "best" and built.agent.geodesic == env.privileged_geodesic
    assert built.extra == {"recogniser": "ground-truth"} and built.agent.eligible is None
    held = build_agent("best-frontier", env, load_config("micro", ["eval.frontier_guardrail=true"]), seed=0)
    assert held.extra == {"recogniser": "ground-truth", "frontier_guardrail": 2.0}
    assert agent_label({"agent": "best-frontier", "extra": held.extra}) == "best-frontier [guardrail r=2]"
    view = _view(4, 0)
    mask = held.agent.eligible(view)
    assert mask.tolist() == eligible_frontiers(view.frontiers, view.position, 2.0, 0.5).tolist() and mask.any()
