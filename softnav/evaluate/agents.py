"""The agents `softnav eval --agent NAME` knows, built for one environment."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from softnav.config import Config
from softnav.policy.baselines import FrontierAgent, RandomAgent
from softnav.teacher.privileged import GroundTruthRecogniser, OracleAgent, TeacherAgent

STEP_AGENTS = ("oracle", "random")
DECISION_AGENTS = ("random-frontier", "nearest-frontier", "teacher", "teacher-closest", "teacher-mixed")
AGENTS = STEP_AGENTS + DECISION_AGENTS
NEEDS_CHECKPOINT: tuple[str, ...] = ()


class AgentError(ValueError):
    """An unknown agent, or one asked for without what it needs."""


@dataclass
class BuiltAgent:
    agent: Any
    steps_itself: bool  # True: the agent picks every action; False: it uses the decision protocol


def check_agent(name: str, checkpoint: str | None) -> None:
    if name not in AGENTS:
        raise AgentError(f"unknown agent '{name}': expected one of {', '.join(AGENTS)}")
    if name in NEEDS_CHECKPOINT and checkpoint is None:
        raise AgentError(f"agent '{name}' needs --checkpoint DIR (a directory written by `softnav train`)")
    if checkpoint is not None and not Path(checkpoint).is_dir():
        raise AgentError(f"--checkpoint {checkpoint}: no such directory")


def build_agent(name: str, env: Any, cfg: Config, seed: int, checkpoint: str | None = None) -> BuiltAgent:
    check_agent(name, checkpoint)
    if name == "oracle":
        return BuiltAgent(OracleAgent(env, goal_radius=cfg.sim.success_distance * 0.6), steps_itself=True)
    if name == "random":
        return BuiltAgent(RandomAgent(seed), steps_itself=True)
    if name in ("random-frontier", "nearest-frontier"):
        return BuiltAgent(FrontierAgent(name.split("-")[0], GroundTruthRecogniser(), seed), steps_itself=False)
    strategy = "best" if name == "teacher" else name.split("-")[1]
    return BuiltAgent(TeacherAgent(env, strategy=strategy, seed=seed), steps_itself=False)
