"""Tables of multi-goal runs (GOAT, SG3D) as the benchmarks define them, from result lines.

A multi-goal line carries its `task` and one record per sub-task (`extra.subtasks`: goal type,
success, SPL, ...; `evaluate.evaluation.add_subtasks`). Every number here is recomputed from
those records:

- **GOAT-Bench**: SR and SPL over every sub-task of the split (each sub-task's SPL restarts where
  it began), task SR (episodes whose every sub-task succeeded), partial success (the mean over
  episodes of the share of sub-tasks that succeeded), and SR / SPL per goal type;
- **SG3D**: s-SR (mean step success over every step), t-SR (episodes whose every step
  succeeded) and SPL per step.

`compare_multigoal` is the paired bootstrap of two runs by episode on partial success (s-SR per
episode), the episode's mean sub-task SPL and task success (a line's own `success`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from softnav.evaluate.stats import Comparison, paired_bootstrap
from softnav.evaluate.tables import agent_label, count_once, percent, render_table, split_rank
from softnav.types import GOAL_TYPES


@dataclass(frozen=True)
class MultiGoalRow:
    """One agent on one split of a multi-goal task; rates as fractions."""

    agent: str
    task: str
    split: str
    episodes: int
    subtasks: int
    sr: float  # sub-task success rate (SG3D's s-SR)
    spl: float  # mean sub-task SPL
    task_sr: float  # GOAT's task success, SG3D's t-SR
    partial: float  # mean over episodes of the share of sub-tasks that succeeded
    by_type: dict[str, tuple[int, float, float]]  # goal type -> (sub-tasks, SR, SPL)


def subtasks(record: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    """One multi-goal result line's sub-task records, in order (`extra.subtasks`)."""
    extra = record.get("extra") or {}
    subtasks = extra.get("subtasks")
    if not isinstance(subtasks, list) or not subtasks:
        raise ValueError(
            f"episode {record.get('episode_id')!r}: no sub-task records (extra.subtasks); expected a line of"
            " `softnav eval --task goat|sg3d`"
        )
    return subtasks


def multigoal_rows(records: Iterable[Mapping[str, Any]]) -> list[MultiGoalRow]:
    """One row per agent, task and split; an episode that appears twice in one row is an error (two
    runs of one agent, e.g. two checkpoints, would otherwise be pooled into one row), as in `summarize`."""
    groups: dict[tuple[str, str, str], list[Mapping[str, Any]]] = {}
    seen: set[tuple[str, ...]] = set()
    for record in records:
        task = str((record.get("extra") or {}).get("task", ""))
        key = (agent_label(record), task, str(record["split"]))
        count_once(seen, key, str(record["episode_id"]), f"{task or 'the task'} split {key[2]!r}")
        groups.setdefault(key, []).append(record)
    rows = []
    for (agent, task, split), members in groups.items():
        subs = [s for r in members for s in subtasks(r)]
        success = np.array([float(s["success"]) for s in subs])
        spl = np.array([float(s["spl"]) for s in subs])
        per_episode = [[float(s["success"]) for s in subtasks(r)] for r in members]
        by_type = {}
        for goal_type in GOAL_TYPES:
            mask = np.array([s["goal_type"] == goal_type for s in subs])
            if mask.any():
                by_type[goal_type] = (int(mask.sum()), float(success[mask].mean()), float(spl[mask].mean()))
        rows.append(
            MultiGoalRow(
                agent=agent,
                task=task,
                split=split,
                episodes=len(members),
                subtasks=len(subs),
                sr=float(success.mean()),
                spl=float(spl.mean()),
                task_sr=float(np.mean([all(v > 0.5 for v in e) for e in per_episode])),
                partial=float(np.mean([np.mean(e) for e in per_episode])),
                by_type=by_type,
            )
        )
    return sorted(rows, key=lambda row: (row.task, row.agent, split_rank(row.split)))


def multigoal_table(records: Iterable[Mapping[str, Any]], fmt: str = "markdown") -> str:
    """GOAT rows (SR, SPL, task SR, partial, per goal type) and SG3D rows (s-SR, t-SR, SPL), in %."""
    rows = multigoal_rows(records)
    if not rows:
        raise ValueError("multigoal_table needs at least one result line")
    out = []
    goat = [r for r in rows if r.task != "sg3d"]
    sg3d = [r for r in rows if r.task == "sg3d"]
    if goat:
        headers = ["Agent", "Split", "Episodes", "Sub-tasks", "SR", "SPL", "Task SR", "Partial"]
        headers += [f"{t} SR / SPL" for t in GOAL_TYPES]
        body = []
        for r in goat:
            cells = [r.agent, r.split, str(r.episodes), str(r.subtasks)]
            cells += [percent(r.sr), percent(r.spl), percent(r.task_sr), percent(r.partial)]
            for t in GOAL_TYPES:
                n, sr, spl = r.by_type.get(t, (0, None, None))
                cells.append(f"{percent(sr)} / {percent(spl)} ({n})" if n else "—")
            body.append(cells)
        out.append(render_table(headers, body, fmt, right=[False, False] + [True] * (len(headers) - 2)))
    if sg3d:
        headers = ["Agent", "Split", "Episodes", "Steps", "s-SR", "t-SR", "SPL"]
        body = [
            [r.agent, r.split, str(r.episodes), str(r.subtasks), percent(r.sr), percent(r.task_sr), percent(r.spl)]
            for r in sg3d
        ]
        out.append(render_table(headers, body, fmt, right=[False, False] + [True] * 5))
    return "\n\n".join(out)


def episode_record(record: Mapping[str, Any]) -> dict[str, Any]:
    """A line with its episode-level multi-goal scores as fields the bootstrap reads."""
    subs = subtasks(record)
    success = [float(s["success"]) for s in subs]
    return {
        **record,
        "success": float(np.mean(success)),
        "spl": float(np.mean([float(s["spl"]) for s in subs])),
        "task_success": float(all(v > 0.5 for v in success)),
    }


MULTIGOAL_METRICS = ("sr", "spl", "task_success")  # "sr": partial success (s-SR) per episode


def is_multigoal(records: Sequence[Mapping[str, Any]]) -> bool:
    """Whether result lines are a multi-goal run's (they carry their sub-tasks)."""
    return bool(records) and all((r.get("extra") or {}).get("task") in ("goat", "sg3d") for r in records)


def compare_multigoal(
    a: Sequence[Mapping[str, Any]],
    b: Sequence[Mapping[str, Any]],
    resamples: int = 10_000,
    seed: int = 0,
    label_a: str = "A",
    label_b: str = "B",
) -> Comparison:
    """Paired bootstrap of B - A by episode on partial success ("sr"), SPL and task success."""
    return paired_bootstrap(
        [episode_record(r) for r in a], [episode_record(r) for r in b],
        metrics=MULTIGOAL_METRICS, resamples=resamples, seed=seed, label_a=label_a, label_b=label_b,
    )  # fmt: skip
