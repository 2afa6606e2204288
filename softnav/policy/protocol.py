"""The decision protocol every agent shares (MTU3D's and the paper's), for every benchmark.

At each decision the agent looks around (12 x 30 degree turns, counted against the step
budget), its own map, frontiers and object bank are updated from what it saw, the agent
chooses a target (a frontier, or an object to go to and stop at), and the environment's path
follower drives there with discrete actions. No frontier and no object → the rescue rule.

This is the only agent loop in the project: an agent is the `decide` function, a benchmark is
episodes plus a metric. The loop (`decision_loop`) is a generator: it yields commands (`Act`: a
look-around turn or STOP; `Drive`: go to a target) and is sent the events they cause
(`Observed` after every step, `Arrival` at the end of a drive). `run_decision_agent` executes the
commands in an environment (`execute`, with the environment's path follower, `follow`), and
`softnav serve` executes them on a robot, so both run this same loop. The loop reaches the
environment only through `NavigationEnv`, so `policy` never imports the simulator; the follower
is the environment's (privileged, as the paper's GreedyGeodesicFollower on the navmesh), the
choice of target never is.

Lifelong episodes (GOAT-Bench, SG3D): an episode may hold several sub-tasks. STOP ends the
running one; when the environment says the episode goes on (the `Observed` after STOP is not
`episode_over`), the loop carries on with the same map, object bank, visited list and agent
state (its visual memory), and the next view gives the agent the new instruction
(`Observed.goal`, `Observed.subtask`). `protocol.max_decisions` counts per sub-task (spent, the loop ends,
as it always has; 12 look-around steps a decision spend the step budget first).

Rescue (paper: "re-triggers exploration from the agent's current position"): the visited
list is cleared so retired frontiers become candidates again and the agent looks around once
more; a second rescue in a row with nothing new ends the episode with STOP.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Generator
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from softnav.geometry import EpisodeFrame, MapGrid, yaw_of_direction
from softnav.mapping.config import MappingConfig, PerceptionConfig
from softnav.mapping.frontiers import FrontierTracker
from softnav.mapping.object_bank import ObjectBank
from softnav.mapping.occupancy import OccupancyMap
from softnav.mapping.segmenter import GeometricSegmenter, check_perception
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
    def subtask_index(self) -> int: ...
    @property
    def steps(self) -> int: ...
    @property
    def steps_left(self) -> int: ...  # of the running sub-task's step budget
    @property
    def stop_called(self) -> bool: ...
    def get_metrics(self) -> dict[str, float]: ...
    def privileged_follower_action(self, goal: np.ndarray, goal_radius: float) -> int: ...
    def privileged_geodesic(self, position: np.ndarray, goals: np.ndarray | None = None) -> float: ...
    @property
    def privileged_goal_points(self) -> np.ndarray: ...
    def privileged_navigable(self) -> tuple[np.ndarray, MapGrid]: ...
    def privileged_object_categories(self, episode: EpisodeSpec) -> dict[int, str]: ...
    def privileged_check_episodes(self, episodes: list[EpisodeSpec], tolerance: float) -> None: ...
    def keep_scenes(self, n: int) -> None: ...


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
    subtask: int = 0  # which sub-task of a multi-goal episode is running
    goal_image: np.ndarray | None = None  # an image goal's view (H x W x 3 uint8), when the sub-task has one
    steps_left: int | None = None  # steps left in the sub-task's budget; None: not known (a robot)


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
    return base_pose_of(obs["pose"], camera_height)


def base_pose_of(camera_to_world: np.ndarray, camera_height: float) -> tuple[np.ndarray, float]:
    """The base position and yaw of a camera-to-world matrix (camera `camera_height` above the base)."""
    matrix = np.asarray(camera_to_world)
    position = matrix[:3, 3] - np.array([0.0, camera_height, 0.0])
    forward = -matrix[:3, 2]
    return position, yaw_of_direction(forward)


class MapState:
    """The agent's own map of one episode: occupancy, object bank and visited targets."""

    def __init__(
        self,
        cfg: MappingConfig,
        start_position: np.ndarray,
        floor_y: float,
        perception: PerceptionConfig | None = None,
    ) -> None:
        self.cfg = cfg
        self.grid = MapGrid.centered(start_position, cfg.resolution, cfg.size_cells)
        self.occupancy = OccupancyMap(cfg, self.grid, floor_y=floor_y)
        self.bank = ObjectBank(cfg)
        self.floor_y = floor_y
        self.tracker = FrontierTracker()
        perception = perception or PerceptionConfig()
        check_perception(perception)
        # instance keys from the simulator's ids (ground-truth) or from depth + RGB + pose alone
        self.segmenter = GeometricSegmenter(perception) if perception.segmenter == "geometric" else None

    @property
    def visited(self) -> list[np.ndarray]:
        return self.tracker.visited

    def integrate(self, frame: Frame) -> None:
        self.occupancy.update(frame)
        if self.segmenter is not None:
            frame = dataclasses.replace(frame, semantic=self.segmenter.segment(frame, self.floor_y))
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


@dataclass
class Act:
    """Command: take one discrete action (a look-around turn, or STOP) and report what followed."""

    action: int
    render: bool


@dataclass
class Drive:
    """Command: drive to the decision's target; report every step, then an `Arrival`.

    `radius` is how close counts as arrived; after `max_steps` steps the drive gives up. A robot's
    own waypoint controller executes this; in the simulator, the shortest-path follower does.
    """

    decision: Decision
    radius: float
    max_steps: int
    render: bool
    timing_s: float = 0.0  # seconds the agent took to decide


@dataclass
class Observed:
    """Event: what one step left behind (the frame when one was rendered, always the pose)."""

    camera_to_world: np.ndarray  # (4, 4) the camera's pose after the step
    steps: int  # steps taken in the episode so far
    episode_over: bool
    frame: Frame | None = None
    goal: str | None = None  # the goal as the task gives it (`objectgoal`); None: the episode's category
    subtask: int = 0  # the running sub-task of a multi-goal episode
    goal_image: np.ndarray | None = None  # the image goal's view (`instance_imagegoal`), if any
    steps_left: int | None = None  # steps left in the running sub-task's budget; None: not known


@dataclass
class Arrival:
    """Event: a `Drive` ended; `reached` says whether the target was reached."""

    reached: bool


Command = Act | Drive
Event = Observed | Arrival
LoopResult = tuple[dict[str, Any], EpisodeTrace]


def decision_loop(
    agent: DecisionAgent,
    episode: EpisodeSpec,
    first: Observed,
    protocol: ProtocolConfig,
    mapping: MappingConfig,
    camera_height: float,
    perception: PerceptionConfig | None = None,
    clock: Any = None,
    state: MapState | None = None,
) -> Generator[Command, Event, LoopResult]:
    """Algorithm 1 of the paper as a generator: it yields commands and is sent the events they
    cause, so the simulator (`run_decision_agent`) and a robot session (`softnav.serve`) drive the
    same loop. `first` is the observation at reset; `state`, an empty map to fill (built from the
    first pose when None), lets a caller check a frame against it before sending it; returns
    counters and a trace."""
    import time

    clock = clock or time.perf_counter
    trace = EpisodeTrace()
    agent.reset(episode)
    if first.frame is None:
        raise ValueError("the first observation of an episode must carry a frame")
    start_position, start_yaw = base_pose_of(first.camera_to_world, camera_height)
    if state is None:
        state = MapState(mapping, start_position, floor_y=float(start_position[1]), perception=perception)
    frame = EpisodeFrame(tuple(start_position), start_yaw)  # type: ignore[arg-type]
    counters = {"decisions": 0, "parse_failures": 0, "rescues": 0}
    state.integrate(first.frame)
    agent.observe(first.frame)
    last = first
    consecutive_rescues = 0

    def take(event: Event) -> Observed:
        """Record the position and map the frame, if one came."""
        if not isinstance(event, Observed):
            raise ProtocolViolation(f"expected the observation after a step, got {type(event).__name__}")
        trace.positions.append(base_pose_of(event.camera_to_world, camera_height)[0])
        if event.frame is not None:
            state.integrate(event.frame)
            agent.observe(event.frame)
        return event

    subtask_decisions = 0
    current_subtask = first.subtask

    def next_subtask() -> bool:
        """After a STOP: whether the episode goes on with another sub-task (same map and bank)."""
        nonlocal subtask_decisions, consecutive_rescues, current_subtask
        subtask_decisions = 0
        consecutive_rescues = 0
        current_subtask = last.subtask
        return not last.episode_over

    while not last.episode_over and subtask_decisions < protocol.max_decisions:
        recent: list[Frame] = []
        for _ in range(protocol.look_around_turns):
            if last.episode_over:
                break
            last = take((yield Act(TURN_LEFT, render=True)))
            if last.frame is not None:
                recent.append(last.frame)
        if last.episode_over:
            break
        if last.subtask != current_subtask:  # the step budget ended a sub-task without a STOP
            next_subtask()
        position, yaw = base_pose_of(last.camera_to_world, camera_height)
        frontiers = state.frontiers(position)
        view = AgentView(
            step=last.steps,
            decision_index=counters["decisions"],
            instruction=last.goal if last.goal is not None else episode.object_category,
            position=position,
            yaw=yaw,
            frame=frame,
            occupancy=state.occupancy,
            frontiers=frontiers,
            objects=state.bank.objects(),
            recent_frames=recent,
            subtask=last.subtask,
            goal_image=last.goal_image,
            steps_left=last.steps_left,
        )
        started = clock()
        decision = agent.decide(view)
        timing = clock() - started
        counters["decisions"] += 1
        subtask_decisions += 1
        counters["parse_failures"] += int(not decision.parse_ok)
        trace.targets.append(decision)
        if decision.rescue:
            counters["rescues"] += 1
            consecutive_rescues += 1
            if consecutive_rescues >= 2 and not state.visited:
                last = take((yield Act(STOP, render=False)))
                if next_subtask():
                    continue
                break
            state.visited.clear()
            continue
        consecutive_rescues = 0
        radius = protocol.object_stop_radius if decision.kind == OBJECT else protocol.frontier_reach_radius
        drive = Drive(decision, radius, protocol.max_steps_per_target, protocol.observe_while_driving, timing)
        event = yield drive
        while isinstance(event, Observed):
            last = take(event)
            event = yield drive
        reached = event.reached
        if last.subtask != current_subtask:  # the budget ended the sub-task on the way: no STOP for it
            next_subtask()
            continue
        if decision.stop_at_target:
            if not last.episode_over:
                last = take((yield Act(STOP, render=False)))
            if next_subtask():
                continue
            break
        if reached or decision.kind == FRONTIER:
            state.tracker.mark_visited(np.asarray(decision.target, dtype=np.float64))
    trace.occupancy = state.occupancy
    trace.frontiers = (
        state.frontiers(base_pose_of(last.camera_to_world, camera_height)[0]) if not last.episode_over else []
    )
    return counters, trace


class ProtocolViolation(ValueError):
    """An event that does not answer the command the loop is waiting on."""


def observed(obs: Observations, env: NavigationEnv) -> Observed:
    """The event of one environment step (the frame when the step rendered one)."""
    frame = frame_from_observations(obs, env.hfov) if "depth" in obs else None
    return Observed(
        np.asarray(obs["pose"]), env.steps, env.episode_over, frame, obs.get("objectgoal"),
        int(obs.get("subtask", 0)), obs.get("instance_imagegoal"), env.steps_left,
    )  # fmt: skip


def follow(env: NavigationEnv, drive: Drive) -> Generator[Observed, None, bool]:
    """Execute a `Drive` with the environment's shortest-path follower: the simulator's waypoint
    controller. Yields the event of every step; returns whether the target was reached. A drive
    ends, unreached, when the step budget ends the sub-task it was chosen for."""
    subtask = env.subtask_index
    for _ in range(drive.max_steps):
        if env.episode_over or env.subtask_index != subtask:
            return False
        action = env.privileged_follower_action(drive.decision.target, drive.radius)
        if action == STOP:
            return True
        yield observed(env.step(action, observe=drive.render), env)
    return False


def run_decision_agent(
    env: NavigationEnv,
    agent: DecisionAgent,
    episode: EpisodeSpec,
    protocol: ProtocolConfig,
    mapping: MappingConfig,
    camera_height: float,
    perception: PerceptionConfig | None = None,
) -> LoopResult:
    """Algorithm 1 of the paper on the shared protocol in the simulator; returns counters and a trace."""
    obs = env.reset(episode, observe=True)
    loop = decision_loop(agent, episode, observed(obs, env), protocol, mapping, camera_height, perception)
    return drive_loop(loop, lambda command: execute(env, command))


def execute(env: NavigationEnv, command: Command) -> Generator[Event, None, None]:
    """The events of one command in the simulator: one step for an `Act`, the drive's steps and
    its `Arrival` for a `Drive`."""
    if isinstance(command, Act):
        yield observed(env.step(command.action, observe=command.render), env)
        return
    reached = yield from follow(env, command)
    yield Arrival(reached)


def drive_loop(loop: Generator[Command, Event, LoopResult], run: Any) -> LoopResult:
    """Run `loop` to its end, sending it every event that `run(command)` yields."""
    try:
        command = next(loop)
        while True:
            for event in run(command):
                following = loop.send(event)
            command = following
    except StopIteration as done:
        return done.value  # type: ignore[no-any-return]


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
