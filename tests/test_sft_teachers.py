"""The SFT teachers that `reproduce.sft_teacher` names: the privileged frontier choice held to
SoftNav's guardrail picks, at every frontier decision, the eligible frontier nearest the goal by
geodesic path, and its samples point at that frontier's token."""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest
from _train_helpers import write_random_checkpoint
from conftest import MICRO_OVERRIDES

from softnav.config import load_config
from softnav.encoders.visual import VisualStream
from softnav.policy.agents import load_frozen_encoder
from softnav.policy.baselines import FrontierAgent
from softnav.policy.decision import eligible_frontiers
from softnav.policy.protocol import AgentView, run_decision_agent
from softnav.sim.benchmark import load_episodes
from softnav.sim.env import make_env
from softnav.teacher.collect_sft import RecordingPolicy, collect_sft_samples, sft_teacher
from softnav.types import FRONTIER, Decision


class _Spy:
    """Keeps each view's frontiers and the teacher's decision (what the test checks against)."""

    def __init__(self, teacher: FrontierAgent) -> None:
        self.teacher = teacher
        self.name = teacher.name
        self.seen: list[tuple[AgentView, Decision]] = []

    def reset(self, episode) -> None:
        self.teacher.reset(episode)

    def decide(self, view: AgentView) -> Decision:
        decision = self.teacher.decide(view)
        frontiers = [replace(f, waypoint=f.waypoint.copy()) for f in view.frontiers]
        self.seen.append((replace(view, frontiers=frontiers, position=view.position.copy()), decision))
        return decision


def test_the_guarded_privileged_teacher_takes_the_eligible_frontier_nearest_the_goal(micro_benchmark, tmp_path):
    _, data_dir = micro_benchmark
    overrides = [*MICRO_OVERRIDES, "reproduce.sft_teacher=best-eligible-frontier", "decision.ratio=1.2"]
    cfg = load_config("micro", overrides, seed=0)
    encoder = load_frozen_encoder(str(write_random_checkpoint(tmp_path / "ckpt", cfg) / "encoder"))
    env = make_env(cfg.sim, data_dir)
    teacher = sft_teacher(cfg, env, encoder, seed=0)
    assert isinstance(teacher, FrontierAgent) and teacher.choice == "best"
    spy = _Spy(teacher)
    recorder = RecordingPolicy(spy, encoder, VisualStream(cfg.visual).eval(), cfg.visual.memory_frames, cfg)
    checked = restricted = 0
    for episode in load_episodes(data_dir, "train")[:2]:
        spy.seen.clear()
        run_decision_agent(env, recorder, episode, cfg.protocol, cfg.mapping, camera_height=cfg.sim.camera_height)
        for (view, decision), sample in zip(spy.seen, recorder.samples, strict=False):
            if decision.kind != FRONTIER:
                continue
            eligible = eligible_frontiers(view.frontiers, view.position, cfg.decision.ratio, cfg.decision.ratio_floor)
            geodesic = np.array([env.privileged_geodesic(f.waypoint) for f in view.frontiers])
            chosen = [f.frontier_id for f in view.frontiers].index(decision.entity_id)
            assert eligible[chosen], "the teacher chose a frontier outside SoftNav's guardrail"
            assert geodesic[chosen] == geodesic[eligible].min()
            restricted += int(geodesic[chosen] > geodesic.min())  # the guardrail changed the choice
            assert sample.target_kind == FRONTIER and sample.target_index >= 0
            assert np.allclose(sample.scene.positions[sample.target_index], decision.target)
            checked += 1
    assert checked >= 3 and restricted >= 1  # the check has teeth: the guardrail binds at r = 1.2


def test_an_unknown_sft_teacher_is_named_before_any_episode_runs(micro_benchmark, tmp_path):
    _, data_dir = micro_benchmark
    overrides = [*MICRO_OVERRIDES, "reproduce.sft_teacher=mtu3d"]
    cfg = load_config("micro", overrides, seed=0)
    with pytest.raises(ValueError, match=re.escape("reproduce.sft_teacher 'mtu3d': expected one of 3d-policy,")):
        collect_sft_samples(cfg, "micro", overrides, data_dir, tmp_path / "no-encoder", tmp_path / "out", 10)
    assert not (tmp_path / "out").exists()
