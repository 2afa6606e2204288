"""The task seam: a benchmark is episodes plus how their goals are given, when an episode ends,
and a metric — one `Task` object, so that the one agent loop serves every benchmark.

`ObjectGoalTask` is HM3D-OVON's open-vocabulary object-goal navigation: each episode names one
object category, given to the agent as the `objectgoal` observation; the episode ends when the
agent calls STOP or its step budget runs out; success is STOP within `sim.success_distance`
(geodesic) of a view point of any goal instance, and SPL / SoftSPL follow habitat-lab
(`sim.metrics`). Its splits come from the task's own data (`data/ovon_eval_categories.json`:
`train` plus each evaluation list), in that file's order. The episode files themselves are read
by `sim.episode_files` (OVON's released layout); this layer only says what they mean.

A multi-goal or sequential task is another `Task`: `MultiGoalTask` is GOAT-Bench's lifelong
multi-modal navigation and SG3D's sequential navigation (as MTU3D runs it). Every task gives the
environment its episodes' sub-goals (`subgoals`): an object-goal episode is one, a GOAT episode
5-10, an SG3D activity one per step. The environment runs them in turn in one episode: STOP (or
the sub-task's step budget) ends a sub-task and starts the next from where the agent is, and the
metrics restart at each (`sim.metrics.SubTaskMetrics`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from softnav.geometry import EpisodeFrame
from softnav.sim.episode_files import read_split, read_task_split
from softnav.sim.metrics import NavigationMetrics
from softnav.sim.vocabulary import SPLITS
from softnav.types import EpisodeSpec, ImageGoal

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


@dataclass(frozen=True)
class SubGoal:
    """One sub-task as the environment runs it: what the goal observation says, where success is
    measured, and the image goal's camera for an image goal."""

    index: int
    goal_type: str  # object | description | image
    category: str
    instruction: str  # the `objectgoal` observation while this sub-task runs
    points: np.ndarray  # (V, 3) view points that count
    image: ImageGoal | None = None


class Task(Protocol):
    """What the environment, the evaluation and the report need to know of a benchmark's task."""

    name: str
    splits: tuple[Split, ...]

    def split(self, name: str) -> Split: ...
    def root(self, data_dir: Path) -> Path: ...
    def episodes(self, data_dir: Path, split: str) -> list[EpisodeSpec]: ...
    def episode_frames(self, data_dir: Path, split: str) -> dict[str, EpisodeFrame]: ...
    def goal_observation(self, episode: EpisodeSpec) -> str: ...
    def goal_points(self, episode: EpisodeSpec) -> np.ndarray: ...
    def subgoals(self, episode: EpisodeSpec) -> list[SubGoal]: ...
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

    def root(self, data_dir: Path) -> Path:
        """Where the task's episode files live under a benchmark directory."""
        return Path(data_dir)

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

    def subgoals(self, episode: EpisodeSpec) -> list[SubGoal]:
        """One: the episode's category."""
        return [
            SubGoal(0, "object", episode.object_category, self.goal_observation(episode), self.goal_points(episode))
        ]

    def episode_over(self, stop_called: bool, steps: int, max_steps: int) -> bool:
        """Whether a (sub-)task is over: STOP, or `max_steps` steps in it."""
        return stop_called or steps >= max_steps

    def metrics(self, distance_to_goal: Callable[[np.ndarray], float], success_distance: float) -> NavigationMetrics:
        return NavigationMetrics(distance_to_goal, success_distance=success_distance)


OBJECT_GOAL = ObjectGoalTask()

# the multi-goal tasks' splits and how reports title them (GOAT-Bench's and SG3D's names)
_TASK_SPLITS = {
    "goat": (("train", "Train"), ("val_seen", "Val Seen"), ("val_seen_synonyms", "Val Seen Synonyms"),
             ("val_unseen", "Val Unseen")),
    "sg3d": (("train", "Train"), ("val", "Val")),
}  # fmt: skip


class MultiGoalTask(ObjectGoalTask):
    """GOAT-Bench (`goat`) or SG3D (`sg3d`) on the benchmark's homes (module docstring).

    Episodes live in `<data>/<name>/<split>/content/` (`sim.multigoal`). A sub-task's goal
    observation is its category (an object goal), its description (a description goal) or, for
    an image goal, its category as MTU3D gives it to a text-conditioned policy, the image itself
    coming as `instance_imagegoal`; an SG3D step's is every step sentence so far, as MTU3D
    accumulates the activity's prompt. The step budget (`sim.max_steps`) is per sub-task."""

    def __init__(self, name: str) -> None:
        if name not in _TASK_SPLITS:
            raise ValueError(f"unknown task '{name}': expected one of {', '.join(_TASK_SPLITS)}")
        self.name = name
        self.splits = tuple(
            Split(split, label, trains=split == "train", novel_names=split in _NOVEL)
            for split, label in _TASK_SPLITS[name]
        )
        self._by_name = {s.name: s for s in self.splits}

    def root(self, data_dir: Path) -> Path:
        return Path(data_dir) / self.name

    def episodes(self, data_dir: Path, split: str) -> list[EpisodeSpec]:
        self.split(split)
        return read_task_split(self.root(data_dir), split)

    def goal_observation(self, episode: EpisodeSpec) -> str:
        return self.subgoals(episode)[0].instruction

    def subgoals(self, episode: EpisodeSpec) -> list[SubGoal]:
        if not episode.subtasks:
            raise ValueError(f"episode '{episode.episode_id}' has no sub-tasks; a {self.name} episode lists its tasks")
        out = []
        for index, sub in enumerate(episode.subtasks):
            sentences = " ".join(s.text for s in episode.subtasks[: index + 1])
            instruction = sentences if self.name == "sg3d" else sub.text
            points = np.concatenate([goal.view_points for goal in sub.goals])
            out.append(SubGoal(index, sub.goal_type, sub.category, instruction, points, sub.image))
        return out


GOAT = MultiGoalTask("goat")
SG3D = MultiGoalTask("sg3d")
TASKS = {"ovon": OBJECT_GOAL, "goat": GOAT, "sg3d": SG3D}


def task_named(name: str) -> ObjectGoalTask:
    """The task `--task NAME` means."""
    if name not in TASKS:
        raise ValueError(f"--task {name!r}: expected one of {', '.join(TASKS)}")
    return TASKS[name]
