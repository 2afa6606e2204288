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
from softnav.geometry import EpisodeFrame
from softnav.mapping.config import MappingConfig
from softnav.mapping.occupancy import OccupancyMap
from softnav.policy.agents import EncoderRecogniser, ThreeDPolicyAgent, load_frozen_encoder, read_heads
from softnav.policy.protocol import AgentView, MapState, run_decision_agent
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


def _encoder(text: TextEncoder, decision_bias: float | None = None) -> SceneEncoder:
    model = SceneEncoder(SMALL, text)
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
    goes = ThreeDPolicyAgent(_encoder(text, decision_bias=20.0), min_grounding=0.0)
    decision = goes.decide(view)
    best = int(np.argmax(goes.last_readout.grounding_probs))
    assert decision.kind == OBJECT and decision.stop_at_target and decision.entity_id == view.objects[best].object_id
    explores = ThreeDPolicyAgent(_encoder(text, decision_bias=-20.0), min_grounding=0.0)
    decision = explores.decide(view)
    best = int(np.argmax(explores.last_readout.frontier_logits))
    assert decision.kind == FRONTIER and not decision.stop_at_target
    assert decision.entity_id == view.frontiers[best].frontier_id
    np.testing.assert_allclose(decision.target, view.frontiers[best].waypoint)
    assert explores.decide(_view(0, 0)).rescue and explores.last_readout is None
    assert explores.decide(_view(0, 3)).rescue  # nothing is the goal and nothing is left to explore


def test_policy_explores_past_a_weakly_grounded_object(text: TextEncoder) -> None:
    view = _view(4, 5)
    encoder = _encoder(text, decision_bias=20.0)  # the decision head says "object"
    top = float(read_heads(encoder, view).grounding_probs.max())
    stops = ThreeDPolicyAgent(encoder, min_grounding=top - 1e-6).decide(view)
    assert stops.kind == OBJECT and stops.stop_at_target
    agent = ThreeDPolicyAgent(encoder, min_grounding=min(1.0, top + 1e-6))
    explores = agent.decide(view)
    assert explores.kind == FRONTIER and not explores.stop_at_target
    assert explores.entity_id == view.frontiers[int(np.argmax(agent.last_readout.frontier_logits))].frontier_id
    for bad in (-0.1, 1.5, "high"):
        with pytest.raises(ValueError, match="min_grounding"):
            ThreeDPolicyAgent(encoder, min_grounding=bad)  # type: ignore[arg-type]


def test_recogniser_obeys_its_threshold(text: TextEncoder) -> None:
    view = _view(3, 6)
    encoder = _encoder(text, decision_bias=20.0)
    top = float(read_heads(encoder, view).grounding_probs.max())
    found = EncoderRecogniser(encoder, threshold=top - 1e-6).find_goal(view)
    assert found is not None and found is view.objects[int(np.argmax(read_heads(encoder, view).grounding_probs))]
    assert EncoderRecogniser(encoder, threshold=min(1.0, top + 1e-6)).find_goal(view) is None
    # the decision head must agree as well: "frontier" means no goal, whatever the threshold
    assert EncoderRecogniser(_encoder(text, decision_bias=-20.0), threshold=0.0).find_goal(view) is None
    assert EncoderRecogniser(encoder, threshold=0.0).find_goal(_view(2, 0)) is None
    for bad in (-0.1, 1.5, "high"):
        with pytest.raises(ValueError, match="threshold"):
            EncoderRecogniser(encoder, threshold=bad)  # type: ignore[arg-type]


def test_policy_runs_an_episode_encoding_once_per_decision(micro_benchmark, text: TextEncoder) -> None:
    cfg, data_dir = micro_benchmark
    encoder = SceneEncoder(dataclasses.replace(SMALL, features=cfg.scene_encoder.features), text)
    calls = []
    original = encoder.encode_features
    encoder.encode_features = lambda *a, **k: calls.append(1) or original(*a, **k)  # type: ignore[method-assign]
    agent = ThreeDPolicyAgent(encoder)
    assert not any(p.requires_grad for p in encoder.parameters()) and not encoder.training
    env = NavEnv(cfg.sim, SceneStore(data_dir / "homes", cfg.sim))
    episode = load_episodes(data_dir, "val_seen")[0]
    protocol = dataclasses.replace(cfg.protocol, max_decisions=3)
    counters, trace = run_decision_agent(env, agent, episode, protocol, cfg.mapping, cfg.sim.camera_height)
    assert 1 <= counters["decisions"] <= 3 and len(trace.targets) == counters["decisions"]
    assert len(calls) == sum(not d.rescue for d in trace.targets)
    metrics = env.get_metrics()
    assert 0.0 <= metrics["spl"] <= metrics["success"] <= 1.0


def test_eval_registry_builds_frozen_encoder_agents(micro_benchmark, tmp_path, text: TextEncoder) -> None:
    cfg, _ = micro_benchmark
    SceneEncoder(SMALL, text).save_pretrained(tmp_path / "run" / "encoder")
    run = str(tmp_path / "run")
    built = build_agent("3d-policy", None, cfg, seed=0, checkpoint=run)
    assert built.agent.name == "3d-policy" and not built.steps_itself
    assert built.extra == {"recogniser": "encoder-heads", "recogniser_threshold": 0.5, "checkpoint": run}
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
