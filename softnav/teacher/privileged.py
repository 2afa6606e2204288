"""Privileged agents and helpers: they read the simulator's ground truth, and say so.

- `GroundTruthRecogniser`: an object is the goal iff its instance is one of the episode's
  goal instances (used by the frontier baselines until a scene encoder recognises objects).
- `OracleAgent`: follows the shortest path to the nearest goal view point and stops — the
  metric's own sanity check.
- `TeacherAgent`: MTU3D's labelling policy: the frontier with the shortest geodesic path to the
  goal (`best`), the nearest frontier (`closest`), or a seeded mix (`mixed`); it goes to the goal
  as soon as an instance is in its bank. It exposes the labels of every decision for
  collecting decision lists.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from softnav.policy.baselines import frontier_decision, nearest_object, object_decision, stable_hash
from softnav.policy.protocol import AgentView, NavigationEnv, Observations, rescue_decision
from softnav.types import Decision, EpisodeSpec, Frame, SceneObject

STRATEGIES = ("best", "closest", "mixed")


def subtask_goals(episode: EpisodeSpec, subtask: int) -> list:
    """The goal instances of the running sub-task (an object-goal episode's are its own)."""
    return episode.subtasks[subtask].goals if episode.subtasks else episode.goals


class GroundTruthRecogniser:
    """Privileged: recognises exactly the episode's goal instances.

    With simulator instance ids an object is a goal when its id is a goal's. Objects from the
    geometric segmenter carry keys of their own, so there (`by_position`) an object is a goal
    when a goal instance's centre lies in its box grown by `margin` metres: a face seen from one
    side spans its object's width and height but not its depth.
    """

    def __init__(self, by_position: bool = False, margin: float = 0.3) -> None:
        self.by_position = by_position
        self.margin = margin
        self._goal_ids: set[int] = set()
        self._goal_centres = np.zeros((0, 3))
        self._episode: EpisodeSpec | None = None
        self._subtask = -1

    def reset(self, episode: EpisodeSpec) -> None:
        self._episode = episode
        self._set_goals(episode.goals)
        self._subtask = 0

    def _set_goals(self, goals: list) -> None:
        self._goal_ids = {goal.object_id for goal in goals}
        self._goal_centres = np.asarray([goal.position for goal in goals], dtype=np.float64).reshape(-1, 3)

    def find_goal(self, view: AgentView) -> SceneObject | None:
        if self._episode is not None and view.subtask != self._subtask:
            self._subtask = view.subtask  # a multi-goal episode: the running sub-task's instances
            self._set_goals(subtask_goals(self._episode, view.subtask))
        if not self.by_position:
            return nearest_object(view, [obj for obj in view.objects if obj.instance_key in self._goal_ids])
        return nearest_object(view, [obj for obj in view.objects if self._holds_goal(obj)])

    def _holds_goal(self, obj: SceneObject) -> bool:
        lo, hi = obj.bbox_min - self.margin, obj.bbox_max + self.margin
        return bool(np.any(np.all((self._goal_centres >= lo) & (self._goal_centres <= hi), axis=1)))


class OracleAgent:
    """Privileged: shortest path to the nearest goal view point, then STOP."""

    name = "oracle"

    def __init__(self, env: NavigationEnv, goal_radius: float) -> None:
        self.env = env
        self.goal_radius = goal_radius
        self._target: np.ndarray | None = None
        self._subtask = 0

    def reset(self, episode: EpisodeSpec) -> None:
        self._target = None
        self._subtask = 0

    def act(self, observations: Observations) -> int:
        if observations.get("subtask", 0) != self._subtask:  # a new sub-task: a new nearest view point
            self._subtask = observations.get("subtask", 0)
            self._target = None
        if self._target is None:
            position = np.asarray(observations["pose"])[:3, 3]
            points = self.env.privileged_goal_points
            distances = [self.env.privileged_geodesic(position, point[None]) for point in points]
            self._target = points[int(np.argmin(distances))]
        return self.env.privileged_follower_action(self._target, self.goal_radius)


@dataclass
class DecisionLabels:
    """The teacher's view of one decision: what was right, whatever it chose."""

    best_frontier: int  # index into the view's frontiers by shortest geodesic; -1 if none
    frontier_geodesics: list[float]
    goal_object: int  # index into the view's objects of the nearest goal instance; -1 if none
    is_object_decision: bool


class TeacherAgent:
    """Privileged MTU3D-style teacher with strategies best / closest / mixed."""

    def __init__(self, env: NavigationEnv, strategy: str = "best", seed: int = 0, mix_best_probability: float = 0.5):
        if strategy not in STRATEGIES:
            raise ValueError(f"teacher strategy '{strategy}': expected one of {STRATEGIES}")
        self.env = env
        self.strategy = strategy
        self.name = "teacher" if strategy == "best" else f"teacher-{strategy}"
        self.seed = seed
        self.mix_best_probability = mix_best_probability
        self._goal_ids: set[int] = set()
        self._episode: EpisodeSpec | None = None
        self._rng = np.random.default_rng(seed)
        self.last_labels: DecisionLabels | None = None

    def reset(self, episode: EpisodeSpec) -> None:
        self._episode = episode
        self._goal_ids = {goal.object_id for goal in episode.goals}
        self._rng = np.random.default_rng([self.seed, stable_hash(episode.episode_id)])
        self.last_labels = None

    def observe(self, frame: Frame) -> None:
        return None

    def labels(self, view: AgentView) -> DecisionLabels:
        if self._episode is not None and self._episode.subtasks:  # the running sub-task's instances
            self._goal_ids = {goal.object_id for goal in subtask_goals(self._episode, view.subtask)}
        geodesics = [self.env.privileged_geodesic(f.waypoint) for f in view.frontiers]
        goal_indices = [i for i, obj in enumerate(view.objects) if obj.instance_key in self._goal_ids]
        goal_object = -1
        if goal_indices:
            goal_object = min(
                goal_indices,
                key=lambda i: float(np.linalg.norm(view.objects[i].center[[0, 2]] - view.position[[0, 2]])),
            )
        finite = [g for g in geodesics if np.isfinite(g)]
        best = int(np.argmin(geodesics)) if finite else -1
        return DecisionLabels(best, geodesics, goal_object, goal_object >= 0)

    def decide(self, view: AgentView) -> Decision:
        labels = self.labels(view)
        self.last_labels = labels
        if labels.is_object_decision:
            return object_decision(view.objects[labels.goal_object], float(view.position[1]))
        if not view.frontiers:
            return rescue_decision(view.position)
        closest = int(np.argmin([float(np.linalg.norm(f.waypoint - view.position)) for f in view.frontiers]))
        use_best = self.strategy == "best" or (
            self.strategy == "mixed" and self._rng.random() < self.mix_best_probability
        )
        index = labels.best_frontier if use_best and labels.best_frontier >= 0 else closest
        return frontier_decision(index, view)
