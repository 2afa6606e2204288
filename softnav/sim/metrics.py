"""Habitat-lab's navigation metrics: DistanceToGoal, Success, SPL and SoftSPL.

They follow habitat-lab's `nav.py` definitions: distance to goal is the geodesic distance to
the nearest view point of any goal instance; success needs STOP within `success_distance`;
SPL uses L = the distance to goal at reset and P = the sum of straight-line moves between
consecutive positions. The metrics are privileged (they read the simulator's geodesics) and
never reach the agent.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass
class EpisodeMetrics:
    distance_to_goal: float
    success: float
    spl: float
    soft_spl: float
    path_length: float
    start_distance: float


class NavigationMetrics:
    """Accumulates one episode's path and yields habitat-lab's metrics at any step."""

    def __init__(self, distance_to_goal: Callable[[np.ndarray], float], success_distance: float = 0.25) -> None:
        self._distance_to_goal = distance_to_goal
        self._success_distance = success_distance
        self._start_distance = float("nan")
        self._last_position: np.ndarray | None = None
        self._path_length = 0.0
        self._called_stop = False

    def reset(self, start_position: np.ndarray) -> None:
        self._start_distance = float(self._distance_to_goal(np.asarray(start_position, dtype=np.float64)))
        if not np.isfinite(self._start_distance):
            raise ValueError(f"the goal is unreachable from the start {list(start_position)}: no geodesic path")
        self._last_position = np.asarray(start_position, dtype=np.float64).copy()
        self._path_length = 0.0
        self._called_stop = False

    def update(self, position: np.ndarray, called_stop: bool = False) -> None:
        if self._last_position is None:
            raise RuntimeError("NavigationMetrics.update() before reset()")
        position = np.asarray(position, dtype=np.float64)
        self._path_length += float(np.linalg.norm(position - self._last_position))
        self._last_position = position.copy()
        self._called_stop = self._called_stop or called_stop

    def compute(self) -> EpisodeMetrics:
        if self._last_position is None:
            raise RuntimeError("NavigationMetrics.compute() before reset()")
        return episode_metrics(
            distance_to_goal=float(self._distance_to_goal(self._last_position)),
            start_distance=self._start_distance,
            path_length=self._path_length,
            called_stop=self._called_stop,
            success_distance=self._success_distance,
        )


def episode_metrics(
    distance_to_goal: float, start_distance: float, path_length: float, called_stop: bool, success_distance: float
) -> EpisodeMetrics:
    """The metric values for one finished (or running) episode, as habitat-lab computes them."""
    success = 1.0 if (called_stop and distance_to_goal < success_distance) else 0.0
    efficiency = start_distance / max(start_distance, path_length) if start_distance > 0 else 1.0
    soft_success = max(0.0, 1.0 - distance_to_goal / start_distance) if start_distance > 0 else 1.0
    return EpisodeMetrics(
        distance_to_goal=distance_to_goal,
        success=success,
        spl=success * efficiency,
        soft_spl=soft_success * efficiency,
        path_length=path_length,
        start_distance=start_distance,
    )


class SubTaskMetrics:
    """habitat-lab's metrics over the sub-tasks of one episode, as GOAT-Bench scores them: each
    sub-task's distance, success, SPL and SoftSPL restart where it begins (L = its goal's geodesic
    from there, P = the moves made in it) and end when it ends (STOP, or its step budget).

    `start(position)` begins the next sub-task, `update` records a move, `finish(steps)` closes the
    current one into `records` (one dict per sub-task, with its `goal_type` and `steps`)."""

    def __init__(self, metrics: list[NavigationMetrics], goal_types: list[str]) -> None:
        if len(metrics) != len(goal_types) or not metrics:
            raise ValueError("SubTaskMetrics needs one NavigationMetrics and one goal type per sub-task")
        self._metrics = metrics
        self._types = goal_types
        self.records: list[dict[str, float | str | int]] = []
        self._running = False

    @property
    def index(self) -> int:
        """The running (or next) sub-task."""
        return len(self.records)

    @property
    def done(self) -> bool:
        return len(self.records) == len(self._metrics)

    def start(self, position: np.ndarray) -> None:
        if self.done or self._running:
            raise RuntimeError("SubTaskMetrics.start() with every sub-task done or one still running")
        self._metrics[self.index].reset(position)
        self._running = True

    def update(self, position: np.ndarray, called_stop: bool = False) -> None:
        if not self._running:
            raise RuntimeError("SubTaskMetrics.update() with no sub-task running")
        self._metrics[self.index].update(position, called_stop)

    def current(self) -> EpisodeMetrics:
        return self._metrics[min(self.index, len(self._metrics) - 1)].compute()

    def finish(self, steps: int) -> dict[str, float | str | int]:
        if not self._running:
            raise RuntimeError("SubTaskMetrics.finish() with no sub-task running")
        values = self._metrics[self.index].compute()
        record: dict[str, float | str | int] = {"goal_type": self._types[self.index], "steps": int(steps)}
        record.update(dataclasses.asdict(values))
        self.records.append(record)
        self._running = False
        return record


def episode_scores(subtasks: list[dict]) -> dict[str, float]:
    """One multi-goal episode's scores from its sub-task records: `task_success` (GOAT's task
    success, SG3D's t-SR: every sub-task succeeded), `partial_success` (the share that did) and
    the mean sub-task SPL and SoftSPL."""
    if not subtasks:
        raise ValueError("an episode's scores need at least one sub-task record")
    success = [float(s["success"]) for s in subtasks]
    return {
        "task_success": float(all(v > 0.5 for v in success)),
        "partial_success": float(np.mean(success)),
        "spl": float(np.mean([float(s["spl"]) for s in subtasks])),
        "soft_spl": float(np.mean([float(s["soft_spl"]) for s in subtasks])),
    }
