"""The SoftNav agent on real micro-benchmark episodes and on hand-made decisions (tiny random models)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from _train_helpers import one_thread

from softnav.config import load_config
from softnav.geometry import EpisodeFrame, MapGrid
from softnav.mapping.occupancy import OccupancyMap
from softnav.policy.policy import SoftNavPolicy
from softnav.policy.protocol import AgentView, run_decision_agent
from softnav.policy.softnav_agent import AgentSetupError, SoftNavAgent
from softnav.sim.benchmark import ensure_benchmark, load_episodes
from softnav.sim.env import NavEnv, SceneStore
from softnav.types import FRONTIER, OBJECT, Frontier, SceneObject

MICRO = [
    "dataset.homes={train: 0, val_seen: 1, val_seen_synonyms: 0, val_unseen: 0}",
    "dataset.episodes_per_home=1",
    "protocol.max_decisions=3",
    "protocol.max_steps_per_target=15",
]
# the LM decides every target (its own stops too), so that every decision of a test exercises it
LM_DECIDES = ["decision.encoder_stop=false", "decision.snap_to_objects=true"]

_threads = pytest.fixture(scope="module", autouse=True)(one_thread)  # tiny matmuls: one thread


@pytest.fixture(scope="module")
def bench_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = load_config("micro", MICRO)
    return ensure_benchmark(tmp_path_factory.mktemp("bench"), cfg, progress=False)


def _view(cfg, n_frontiers: int, n_objects: int, seed: int = 0) -> AgentView:
    rng = np.random.default_rng(seed)
    grid = MapGrid.centered(np.zeros(3), cfg.mapping.resolution, cfg.mapping.size_cells)
    explored = rng.random(grid.shape) < 0.5
    occupancy = OccupancyMap.from_arrays(cfg.mapping, grid, 0.0, explored, np.zeros(grid.shape, bool))
    frontiers = []
    for i in range(n_frontiers):
        angle = 2 * math.pi * i / max(n_frontiers, 1)
        radius = 1.0 + i
        wp = np.array([radius * math.sin(angle), 0.0, -radius * math.cos(angle)])
        frontiers.append(Frontier(i, wp, wp.copy(), 1.0, 2.0))
    objects = []
    for i in range(n_objects):
        center = rng.uniform(-4, 4, 3)
        pts = (center + rng.uniform(-0.2, 0.2, (32, 3))).astype(np.float32)
        objects.append(
            SceneObject(i, i + 1, pts, np.zeros((32, 3), np.uint8), center - 0.2, center + 0.2, 1, 100, 0, 0)
        )
    return AgentView(0, 0, "chair", np.zeros(3), 0.0, EpisodeFrame((0.0, 0.0, 0.0), 0.0), occupancy,
                     frontiers, objects, [])  # fmt: skip


@pytest.mark.parametrize(
    ("interface", "constrained", "marker"),
    [("soft", True, "Scene tokens:"), ("text-hint", False, "frontier 1: "), ("rich-text", True, " m, ")],
)
def test_agent_runs_a_real_episode(bench_dir: Path, interface: str, constrained: bool, marker: str) -> None:
    cfg = load_config("micro", [*MICRO, *LM_DECIDES, f"decision.constrained={str(constrained).lower()}"])
    episode = load_episodes(bench_dir, "val_seen")[0]
    env = NavEnv(cfg.sim, SceneStore(bench_dir / "homes", cfg.sim))
    agent = SoftNavAgent(SoftNavPolicy.random(cfg, interface), cfg, interface)
    counters, trace = run_decision_agent(env, agent, episode, cfg.protocol, cfg.mapping, cfg.sim.camera_height)

    assert counters["decisions"] >= 1 and len(agent.timings) == counters["decisions"]
    failures = sum(not d.parse_ok for d in trace.targets)
    assert counters["parse_failures"] == failures
    if constrained:
        assert failures == 0  # the grammar only lets a well-formed coordinate out
    else:
        assert failures > 0  # a random LM writes no coordinate unless constrained: the fallback counts it
    first = agent.timings[0]
    # the first frame and the look-around were seen; only the newest memory_frames of them are encoded
    assert first.visual_frames == min(cfg.protocol.look_around_turns + 1, cfg.visual.memory_frames)
    assert first.visual_tokens == 15 * first.visual_frames
    assert first.lm_prefill > 0 and first.lm_decode > 0 and first.encoder > 0
    assert marker in agent.last_prompt_text
    assert (first.scene_tokens > 0) == (interface == "soft")


def test_unparseable_answer_falls_back_to_the_nearest_frontier() -> None:
    cfg = load_config("micro", [*LM_DECIDES, "decision.constrained=false"])
    agent = SoftNavAgent(SoftNavPolicy.random(cfg, "text-hint"), cfg, "text-hint")
    view = _view(cfg, 3, 0)
    decision = agent.decide(view)
    assert not decision.parse_ok and not decision.rescue
    assert decision.entity_id == 0  # frontier 0 is the nearest (radius 1 m)
    np.testing.assert_allclose(decision.target, view.frontiers[0].waypoint)


def test_selector_keeps_k_tokens_and_snaps_over_all_entities() -> None:
    cfg = load_config("micro", [*LM_DECIDES, "selector.enabled=true", "selector.k=4", "decision.constrained=true"])
    components = SoftNavPolicy.random(cfg, "soft")
    agent = SoftNavAgent(components, cfg, "soft")
    decision = agent.decide(_view(cfg, 5, 5))
    timing = agent.last_timing
    assert timing is not None and timing.scene_tokens == 4 and timing.selector > 0
    assert decision.parse_ok
    assert agent.last_prompt_text.count(cfg.prompt.placeholder_token) == 4  # no frames observed: scene only


def test_no_entities_means_rescue_without_the_lm() -> None:
    cfg = load_config("micro")
    agent = SoftNavAgent(SoftNavPolicy.random(cfg, "soft"), cfg, "soft")
    decision = agent.decide(_view(cfg, 0, 0))
    assert decision.rescue and decision.parse_ok
    assert agent.last_timing is not None and agent.last_timing.lm_prefill == 0.0


def test_object_answers_stop_and_interface_mismatch_is_refused() -> None:
    cfg = load_config(
        "micro", [*LM_DECIDES, "decision.constrained=true", "decision.ratio=1.0", "decision.ratio_floor=0.01"]
    )
    components = SoftNavPolicy.random(cfg, "soft")
    agent = SoftNavAgent(components, cfg, "soft")
    decision = agent.decide(_view(cfg, 1, 6, seed=3))
    assert decision.kind != OBJECT or decision.stop_at_target
    with pytest.raises(AgentSetupError, match="trained for the 'soft' interface"):
        SoftNavAgent(components, cfg, "text-hint")
    with pytest.raises(AgentSetupError, match="unknown"):
        SoftNavAgent(components, cfg, "pictures")
    with pytest.raises(AgentSetupError, match=r"decision.object_snap_radius -1\.0: expected metres >= 0"):
        SoftNavAgent(components, load_config("micro", [*LM_DECIDES, "decision.object_snap_radius=-1"]), "soft")


def _encoder_stop_agent(overrides: list[str], threshold: float) -> SoftNavAgent:
    """A random SoftNav agent whose encoder's decision threshold accepts every object (-inf) or none (+inf)."""
    cfg = load_config("micro", ["decision.constrained=true", "decision.encoder_stop=true", *overrides])
    components = SoftNavPolicy.random(cfg, "soft")
    components.scene_encoder.decision_threshold = threshold
    return SoftNavAgent(components, cfg, "soft")


def test_encoder_stop_takes_an_accepted_object_without_the_lm() -> None:
    """`decision.encoder_stop`: an object the stop rule accepts is the decision (drive there, STOP),
    the LM is not run; the rule's goal is the best-grounded object."""
    agent = _encoder_stop_agent(["eval.recogniser_threshold=0.0"], -math.inf)
    view = _view(load_config("micro"), 3, 4, seed=1)
    decision = agent.decide(view)
    assert decision.kind == OBJECT and decision.stop_at_target
    assert agent.last_timing is not None and agent.last_timing.lm_prefill == 0.0 and agent.last_timing.encoder > 0
    assert agent.last_lm_readout is None  # the stop rule decided: no LM state to ask the teacher about
    heads = agent.scene_encoder.encode_view(view).heads
    assert heads is not None and decision.entity_id == view.objects[int(np.argmax(heads.grounding_probs))].object_id


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_encoder_stop_with_frontier_snapping_asks_the_lm_for_a_frontier_only(seed: int) -> None:
    """With no object accepted and `decision.snap_to_objects=false` (the paper's §III-D), the LM's
    answer always lands on a frontier, however many objects the view holds."""
    agent = _encoder_stop_agent(["decision.snap_to_objects=false"], math.inf)
    view = _view(load_config("micro"), 3, 8, seed=seed)
    decision = agent.decide(view)
    assert decision.kind == FRONTIER and not decision.stop_at_target and decision.parse_ok
    assert agent.last_timing is not None and agent.last_timing.lm_prefill > 0
    # the heads' readout of the state the LM decided in: one frontier logit per frontier of the view
    assert agent.last_lm_readout is not None and len(agent.last_lm_readout.frontier_logits) == len(view.frontiers)
    agent.reset()
    assert agent.last_lm_readout is None


@pytest.mark.parametrize(("exhausted", "kind"), [("best-object", OBJECT), ("rescue", None)])
def test_encoder_stop_with_no_frontier_left_follows_eval_exhausted(exhausted: str, kind: int | None) -> None:
    agent = _encoder_stop_agent(["decision.snap_to_objects=false", f"eval.exhausted={exhausted}"], math.inf)
    decision = agent.decide(_view(load_config("micro"), 0, 3))
    assert agent.last_timing is not None and agent.last_timing.lm_prefill == 0.0
    if kind is None:
        assert decision.rescue
    else:
        assert decision.kind == kind and decision.stop_at_target


def test_frontier_snapping_without_a_stop_rule_is_refused() -> None:
    from softnav._configbase import ConfigError

    with pytest.raises(ConfigError, match=r"decision\.snap_to_objects = false and decision\.encoder_stop = false"):
        load_config("micro", ["decision.snap_to_objects=false", "decision.encoder_stop=false"])
    with pytest.raises(ConfigError, match=r"decision\.object_snap_radius applies only with decision\.snap_to_objects"):
        load_config("micro", ["decision.snap_to_objects=false", "decision.object_snap_radius=1.0"])
    with pytest.raises(ConfigError, match=r"set decision\.encoder_stop at the top level"):
        load_config("micro", ["sft.frontier_targets=true"])
    cfg = load_config("micro", ["decision.encoder_stop=true"])
    assert cfg.sft_config("soft").frontier_targets
    assert not load_config("micro", LM_DECIDES).sft_config("soft").frontier_targets
    with pytest.raises(AgentSetupError, match=r"decision\.encoder_stop: stop rule min_grounding 2\.0"):
        SoftNavAgent(SoftNavPolicy.random(cfg, "soft"), load_config("micro", [
            "decision.encoder_stop=true", "eval.recogniser_threshold=2.0"]), "soft")  # fmt: skip
