"""The decision protocol every agent shares (MTU3D's and the paper's), for every benchmark.

At each decision the agent looks around (12 x 30 degree turns, counted against the step
budget), its own map, frontiers and object bank are updated from what it saw, the agent
chooses a target (a frontier, or an object to go to and stop at), and the environment's path
follower drives there with discrete actions. No frontier and no object → the rescue rule.

This is the only agent loop in the project: an agent is the `decide` function, a benchmark is
episodes plus a metric. The loop reaches the environment only through `NavigationEnv`, so
`policy` never imports the simulator; the follower is the environment's (privileged, as the
paper's GreedyGeodesicFollower on the navmesh), the choice of target never is.

Rescue (paper: "re-triggers exploration from the agent's current position"): the visited
list is cleared so retired frontiers become candidates again and the agent looks around once
more; a second rescue in a row with nothing new ends the episode with STOP.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from softnav.geometry import EpisodeFrame, MapGrid, yaw_of_direction
from softnav.mapping.config import MappingConfig
from softnav.mapping.frontiers import FrontierTracker
from softnav.mapping.object_bank import ObjectBank
from softnav.mapping.occupancy import OccupancyMap
from softnav.policy.config import ProtocolConfig
from softnav.types import (
    FRONTIER,
    OBJECT,
    STOP,
    TURN_LEFT,
    Decision,
    EpisodeResult,
    EpisodeSpec,
    Frame,
    Frontier,
    SceneObject,
)

Observations = dict[str, Any]


class NavigationEnv(Protocol):
    """What the loop, the evaluation and the teacher need of an environment (the embedded one,
    `softnav.sim.env.make_env`, or an adapter for another simulator). The `privileged_*` members
    read the true scene: the path follower, the metrics' drawing and the teacher use them, an
    agent's choice of target never does (`docs/architecture.md` §2)."""

    hfov: float

    def reset(self, episode: EpisodeSpec, observe: bool = True) -> Observations: ...
    def step(self, action: int, observe: bool = True) -> Observations: ...
    @property
    def episode_over(self) -> bool: ...
    @property
    def steps(self) -> int: ...
    @property
    def stop_called(self) -> bool: ...
    def get_metrics(self) -> dict[str, float]: ...
    def privileged_follower_action(self, goal: np.ndarray, goal_radius: float) -> int: ...
    def privileged_geodesic(self, position: np.ndarray, goals: np.ndarray | None = None) -> float: ...
    @property
    def privileged_goal_points(self) -> np.ndarray: ...
    def privileged_navigable(self) -> tuple[np.ndarray, MapGrid]: ...
    def privileged_object_categories(self, scene_id: str) -> dict[int, str]: ...


@dataclass
class AgentView:
    """Everything an agent may use to decide: its own map and what it has seen. No privileges."""

    step: int
    decision_index: int
    instruction: str  # the goal category, e.g. "toilet"
    position: np.ndarray  # (3,) base position from the pose sensor
    yaw: float
    frame: EpisodeFrame  # the episode frame the LM reads and writes
    occupancy: OccupancyMap
    frontiers: list[Frontier]
    objects: list[SceneObject]
    recent_frames: list[Frame]  # the frames of this decision's look-around


class DecisionAgent(Protocol):
    """An agent that chooses targets; the protocol executes them."""

    name: str

    def reset(self, episode: EpisodeSpec) -> None: ...
    def observe(self, frame: Frame) -> None: ...
    def decide(self, view: AgentView) -> Decision: ...


class StepAgent(Protocol):
    """An agent that picks every action itself (the random and oracle baselines)."""

    name: str

    def reset(self, episode: EpisodeSpec) -> None: ...
    def act(self, observations: Observations) -> int: ...


@dataclass
class EpisodeTrace:
    """What happened, for figures: positions after every step and the chosen targets."""

    positions: list[np.ndarray] = field(default_factory=list)
    targets: list[Decision] = field(default_factory=list)
    occupancy: OccupancyMap | None = None
    frontiers: list[Frontier] = field(default_factory=list)


def rescue_decision(agent_position: np.ndarray, raw_output: str = "", parse_ok: bool = True) -> Decision:
    """No candidate: stay put and let the caller re-trigger exploration (paper Alg. 1, Rescue)."""
    return Decision(
        target=np.asarray(agent_position, dtype=np.float64).copy(),
        kind=FRONTIER,
        entity_id=-1,
        stop_at_target=False,
        raw_output=raw_output,
        parse_ok=parse_ok,
        rescue=True,
    )


def frame_from_observations(obs: Observations, hfov: float) -> Frame:
    depth = obs["depth"]
    return Frame(
        rgb=obs["rgb"],
        depth=depth[..., 0] if depth.ndim == 3 else depth,
        semantic=obs.get("semantic"),
        camera_to_world=obs["pose"],
        hfov=hfov,
        step=int(obs.get("step", 0)),
    )


def base_pose(obs: Observations, camera_height: float) -> tuple[np.ndarray, float]:
    """The base position and yaw from the pose sensor's camera-to-world matrix."""
    matrix = np.asarray(obs["pose"])
    position = matrix[:3, 3] - np.array([0.0, camera_height, 0.0])
    forward = -matrix[:3, 2]
    return position, yaw_of_direction(forward)


class MapState:
    """The agent's own map of one episode: occupancy, object bank and visited targets."""

    def __init__(self, cfg: MappingConfig, start_position: np.ndarray, floor_y: float) -> None:
        self.cfg = cfg
        self.grid = MapGrid.centered(start_position, cfg.resolution, cfg.size_cells)
        self.occupancy = OccupancyMap(cfg, self.grid, floor_y=floor_y)
        self.bank = ObjectBank(cfg)
        self.floor_y = floor_y
        self.tracker = FrontierTracker()

    @property
    def visited(self) -> list[np.ndarray]:
        return self.tracker.visited

    def integrate(self, frame: Frame) -> None:
        self.occupancy.update(frame)
        self.bank.update(frame, step=frame.step, floor_y=self.floor_y)

    def frontiers(self, position: np.ndarray) -> list[Frontier]:
        return self.tracker.update(self.occupancy, position)


def run_step_agent(env: NavigationEnv, agent: StepAgent, episode: EpisodeSpec) -> tuple[dict[str, Any], EpisodeTrace]:
    """Run an agent that acts every step (no decision protocol)."""
    trace = EpisodeTrace()
    agent.reset(episode)
    obs = env.reset(episode, observe=False)
    while not env.episode_over:
        obs = env.step(agent.act(obs), observe=False)
        trace.positions.append(np.asarray(obs["pose"])[:3, 3].copy())
    return {"decisions": 0, "parse_failures": 0, "rescues": 0}, trace


def run_decision_agent(
    env: NavigationEnv,
    agent: DecisionAgent,
    episode: EpisodeSpec,
    protocol: ProtocolConfig,
    mapping: MappingConfig,
    camera_height: float,
) -> tuple[dict[str, Any], EpisodeTrace]:
    """Algorithm 1 of the paper on the shared protocol; returns counters and a trace."""
    trace = EpisodeTrace()
    agent.reset(episode)
    obs = env.reset(episode, observe=True)
    start_position, start_yaw = base_pose(obs, camera_height)
    state = MapState(mapping, start_position, floor_y=float(start_position[1]))
    frame = EpisodeFrame(tuple(start_position), start_yaw)  # type: ignore[arg-type]
    counters = {"decisions": 0, "parse_failures": 0, "rescues": 0}
    first = frame_from_observations(obs, env.hfov)
    state.integrate(first)
    agent.observe(first)
    consecutive_rescues = 0

    def observe_step(action: int, render: bool) -> Frame | None:
        """Step, record the position, and map the frame when one was rendered (returned)."""
        nonlocal obs
        obs = env.step(action, observe=render)
        position, _ = base_pose(obs, camera_height)
        trace.positions.append(position)
        if not (render and "depth" in obs):
            return None
        f = frame_from_observations(obs, env.hfov)
        state.integrate(f)
        agent.observe(f)
        return f

    while not env.episode_over and counters["decisions"] < protocol.max_decisions:
        recent: list[Frame] = []
        for _ in range(protocol.look_around_turns):
            if env.episode_over:
                break
            seen = observe_step(TURN_LEFT, render=True)
            if seen is not None:
                recent.append(seen)
        if env.episode_over:
            break
        position, yaw = base_pose(obs, camera_height)
        frontiers = state.frontiers(position)
        view = AgentView(
            step=env.steps,
            decision_index=counters["decisions"],
            instruction=obs["objectgoal"],  # the goal as the task gives it (OVON: the category name)
            position=position,
            yaw=yaw,
            frame=frame,
            occupancy=state.occupancy,
            frontiers=frontiers,
            objects=state.bank.objects(),
            recent_frames=recent,
        )
        decision = agent.decide(view)
        counters["decisions"] += 1
        counters["parse_failures"] += int(not decision.parse_ok)
        trace.targets.append(decision)
        if decision.rescue:
            counters["rescues"] += 1
            consecutive_rescues += 1
            if consecutive_rescues >= 2 and not state.visited:
                observe_step(STOP, render=False)
                break
            state.visited.clear()
            continue
        consecutive_rescues = 0
        reached = _drive(env, decision, protocol, observe_step)
        if decision.stop_at_target:
            if not env.episode_over:
                observe_step(STOP, render=False)
            break
        if reached or decision.kind == FRONTIER:
            state.tracker.mark_visited(np.asarray(decision.target, dtype=np.float64))
    trace.occupancy = state.occupancy
    trace.frontiers = state.frontiers(base_pose(obs, camera_height)[0]) if not env.episode_over else []
    return counters, trace


def _drive(env: NavigationEnv, decision: Decision, protocol: ProtocolConfig, observe_step: Any) -> bool:
    """Follow the environment's shortest path to the target; True when it got there."""
    radius = protocol.object_stop_radius if decision.kind == OBJECT else protocol.frontier_reach_radius
    for _ in range(protocol.max_steps_per_target):
        if env.episode_over:
            return False
        action = env.privileged_follower_action(decision.target, radius)
        if action == STOP:
            return True
        observe_step(action, render=protocol.observe_while_driving)
    return False


def result_record(
    episode: EpisodeSpec,
    agent_name: str,
    seed: int,
    metrics: dict[str, float],
    counters: dict[str, Any],
    steps: int,
    stop_called: bool,
) -> EpisodeResult:
    return EpisodeResult(
        episode_id=episode.episode_id,
        scene_id=episode.scene_id,
        split=episode.split,
        object_category=episode.object_category,
        success=metrics["success"],
        spl=metrics["spl"],
        soft_spl=metrics["soft_spl"],
        distance_to_goal=metrics["distance_to_goal"],
        path_length=metrics["path_length"],
        geodesic_distance=episode.geodesic_distance,
        steps=steps,
        decisions=int(counters.get("decisions", 0)),
        agent=agent_name,
        seed=seed,
        parse_failures=int(counters.get("parse_failures", 0)),
        rescues=int(counters.get("rescues", 0)),
        stop_called=stop_called,
    )
