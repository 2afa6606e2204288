"""Baseline agents that need no learning: random actions, random, nearest and best frontier.

The frontier baselines explore with the shared decision protocol and go to an object once a
`recognise` function says it is the goal. Recognising objects is the scene encoder's job; until
one is trained, the CLI passes a ground-truth recogniser (privileged, and named so), which
makes these rows an exploration-only comparison: any gap to them is a gap in exploration.
The best frontier (privileged: the shortest geodesic path to the goal, the teacher's label) with
the encoder's recogniser bounds what any frontier chooser can add to that recogniser's stops.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

from softnav.policy.protocol import AgentView, Observations, rescue_decision
from softnav.types import (
    FRONTIER,
    MOVE_FORWARD,
    OBJECT,
    STOP,
    TURN_LEFT,
    TURN_RIGHT,
    Decision,
    EpisodeSpec,
    Frame,
    SceneObject,
)


class Recogniser(Protocol):
    """Finds the instruction's goal among the objects an agent has seen, if it is there."""

    def reset(self, episode: EpisodeSpec) -> None: ...
    def find_goal(self, view: AgentView) -> SceneObject | None: ...


def object_decision(obj: SceneObject, floor_y: float) -> Decision:
    """Go to an object's box centre on the floor and stop there."""
    center = obj.center
    return Decision(
        target=np.array([center[0], floor_y, center[2]]), kind=OBJECT, entity_id=obj.object_id, stop_at_target=True
    )


def frontier_decision(frontier_index: int, view: AgentView) -> Decision:
    frontier = view.frontiers[frontier_index]
    return Decision(
        target=frontier.waypoint.copy(), kind=FRONTIER, entity_id=frontier.frontier_id, stop_at_target=False
    )


def frontier_distances(view: AgentView) -> np.ndarray:
    """Straight-line metres from the agent to each frontier's waypoint (what "nearest" means here)."""
    return np.array([float(np.linalg.norm(f.waypoint - view.position)) for f in view.frontiers])


def nearest_object(view: AgentView, objects: list[SceneObject]) -> SceneObject | None:
    """The object nearest the agent in the floor plane, if any."""
    if not objects:
        return None
    return min(objects, key=lambda obj: float(np.linalg.norm(obj.center[[0, 2]] - view.position[[0, 2]])))


class RandomAgent:
    """Habitat's random baseline: a uniformly random navigation action every step."""

    name = "random"
    actions = (STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT)

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self._rng = np.random.default_rng(seed)

    def reset(self, episode: EpisodeSpec) -> None:
        self._rng = np.random.default_rng([self.seed, stable_hash(episode.episode_id)])

    def act(self, observations: Observations) -> int:
        return int(self._rng.choice(self.actions))


FRONTIER_CHOICES = ("nearest", "random", "best")


class FrontierAgent:
    """Explore frontiers (nearest first, uniformly at random, or the best by a privileged geodesic
    distance to the goal); go to a recognised goal."""

    def __init__(
        self,
        choice: str,
        recognise: Recogniser,
        seed: int,
        geodesic: Callable[[np.ndarray], float] | None = None,
        eligible: Callable[[AgentView], np.ndarray] | None = None,
    ) -> None:
        if choice not in FRONTIER_CHOICES:
            raise ValueError(f"frontier choice '{choice}': expected one of {', '.join(FRONTIER_CHOICES)}")
        if (choice == "best") != (geodesic is not None):
            raise ValueError("the 'best' frontier choice needs a geodesic distance to the goal, and only it reads one")
        self.choice = choice
        self.geodesic = geodesic
        self.eligible = eligible  # a mask of the frontiers it may choose (SoftNav's guardrail); None: all
        self.name = f"{choice}-frontier"
        self.recognise = recognise
        self.seed = seed
        self._rng = np.random.default_rng(seed)

    def reset(self, episode: EpisodeSpec) -> None:
        self._rng = np.random.default_rng([self.seed, stable_hash(episode.episode_id)])
        self.recognise.reset(episode)

    def observe(self, frame: Frame) -> None:
        return None

    def decide(self, view: AgentView) -> Decision:
        goal = self.recognise.find_goal(view)
        if goal is not None:
            return object_decision(goal, float(view.position[1]))
        if not view.frontiers:
            return rescue_decision(view.position)
        allowed = np.flatnonzero(self.eligible(view)) if self.eligible is not None else np.arange(len(view.frontiers))
        if not allowed.size:
            raise ValueError("the frontier guardrail left no frontier to choose; it always keeps the nearest")
        if self.choice == "random":
            return frontier_decision(int(allowed[self._rng.integers(len(allowed))]), view)
        if self.geodesic is not None:  # "best": ties (or a home with no path left) go to the first
            return frontier_decision(
                int(allowed[np.argmin([self.geodesic(view.frontiers[i].waypoint) for i in allowed])]), view
            )
        return frontier_decision(int(np.argmin(frontier_distances(view))), view)


def stable_hash(text: str) -> int:
    """A process-independent hash (Python's `hash` of str is salted per process)."""
    value = 0
    for byte in text.encode("utf-8"):
        value = (value * 1_000_003 + byte) % (2**61 - 1)
    return value
