"""The task seam: a benchmark is episodes plus how their goals are given, when an episode ends,
and a metric — one `Task` object, so that the one agent loop serves every benchmark.

`ObjectGoalTask` is HM3D-OVON's open-vocabulary object-goal navigation: each episode names one
object category, given to the agent as the `objectgoal` observation; the episode ends when the
agent calls STOP or its step budget runs out; success is STOP within `sim.success_distance`
(geodesic) of a view point of any goal instance, and SPL / SoftSPL follow habitat-lab
(`sim.metrics`). Its splits come from the task's own data (`data/ovon_eval_categories.json`:
`train` plus each evaluation list), in that file's order. The episode files themselves are read
by `sim.episode_files` (OVON's released layout); this layer only says what they mean.

A multi-goal or sequential task is another `Task`: its episodes carry several goals, its goal
observation says which is current, and its metric scores each sub-goal (`docs/architecture.md` §7).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from softnav.geometry import EpisodeFrame
from softnav.sim.episode_files import read_split
from softnav.sim.metrics import NavigationMetrics
from softnav.sim.vocabulary import SPLITS
from softnav.types import EpisodeSpec

# How reports title each split (the paper's names).
_LABELS = {"train": "Train", "val_seen": "Val Seen", "val_seen_synonyms": "Val Synonyms", "val_unseen": "Val Unseen"}
# Evaluation splits whose goal names never appear in training homes (zero-shot grounding is measured there).
_NOVEL = frozenset({"val_seen_synonyms", "val_unseen"})


@dataclass(frozen=True)
class Split:
    """One split of a task's episodes."""

    name: str
    label: str  # how reports title it
    trains: bool  # its homes are training homes (settings are chosen on held-out ones, never on an eval split)
    novel_names: bool  # its goal names never appear in training homes


class Task(Protocol):
    """What the environment, the evaluation and the report need to know of a benchmark's task."""

    name: str
    splits: tuple[Split, ...]

    def split(self, name: str) -> Split: ...
    def episodes(self, data_dir: Path, split: str) -> list[EpisodeSpec]: ...
    def episode_frames(self, data_dir: Path, split: str) -> dict[str, EpisodeFrame]: ...
    def goal_observation(self, episode: EpisodeSpec) -> str: ...
    def goal_points(self, episode: EpisodeSpec) -> np.ndarray: ...
    def episode_over(self, stop_called: bool, steps: int, max_steps: int) -> bool: ...
    def metrics(
        self, distance_to_goal: Callable[[np.ndarray], float], success_distance: float
    ) -> NavigationMetrics: ...


class ObjectGoalTask:
    """OVON object-goal navigation (module docstring)."""

    name = "ovon-object-goal"

    def __init__(self) -> None:
        self.splits = tuple(
            Split(name, _LABELS.get(name, name), trains=name == "train", novel_names=name in _NOVEL) for name in SPLITS
        )
        self._by_name = {s.name: s for s in self.splits}

    @property
    def split_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.splits)

    @property
    def eval_splits(self) -> tuple[str, ...]:
        """The splits results are reported on, in the paper's order."""
        return tuple(s.name for s in self.splits if not s.trains)

    @property
    def zero_shot_splits(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.splits if s.novel_names)

    def split(self, name: str) -> Split:
        if name not in self._by_name:
            raise ValueError(f"unknown split '{name}': expected one of {', '.join(self._by_name)}")
        return self._by_name[name]

    def episodes(self, data_dir: Path, split: str) -> list[EpisodeSpec]:
        self.split(split)
        return read_split(Path(data_dir), split)

    def episode_frames(self, data_dir: Path, split: str) -> dict[str, EpisodeFrame]:
        """Each episode's frame (by id) as the environment sets it at reset: start position and heading."""
        frames = {}
        for episode in self.episodes(data_dir, split):
            x, y, z = (float(v) for v in episode.start_pose.xyz)
            frames[episode.episode_id] = EpisodeFrame((x, y, z), float(episode.start_pose.yaw))
        return frames

    def goal_observation(self, episode: EpisodeSpec) -> str:
        """How the goal is given: the category name, as Habitat's `objectgoal` sensor gives it."""
        return episode.object_category

    def goal_points(self, episode: EpisodeSpec) -> np.ndarray:
        """Where success is measured: every view point of every instance of the goal category."""
        return np.concatenate([goal.view_points for goal in episode.goals])

    def episode_over(self, stop_called: bool, steps: int, max_steps: int) -> bool:
        return stop_called or steps >= max_steps

    def metrics(self, distance_to_goal: Callable[[np.ndarray], float], success_distance: float) -> NavigationMetrics:
        return NavigationMetrics(distance_to_goal, success_distance=success_distance)


OBJECT_GOAL = ObjectGoalTask()
