"""Multi-goal metrics on hand-made traces: success within 0.25 m at STOP per sub-task, SPL and
SoftSPL restarting at each sub-task, GOAT's task and partial success and per-type rates, SG3D's
s-SR and t-SR (every step needed)."""

from __future__ import annotations

import numpy as np
import pytest

from softnav.evaluate.multigoal_tables import compare_multigoal, multigoal_rows, multigoal_table
from softnav.sim.metrics import NavigationMetrics, SubTaskMetrics, episode_scores


def line_distance(goal_x: float):
    """Geodesic on a straight corridor along x: |x - goal|."""
    return lambda p: abs(float(p[0]) - goal_x)


def walk(metrics: SubTaskMetrics, xs: list[float], stop: bool = True) -> None:
    for x in xs:
        metrics.update(np.array([x, 0.0, 0.0]))
    if stop:
        metrics.update(np.array([xs[-1], 0.0, 0.0]), called_stop=True)


def test_spl_restarts_at_every_subtask():
    m = SubTaskMetrics(
        [NavigationMetrics(line_distance(2.0)), NavigationMetrics(line_distance(5.0))], ["object", "image"]
    )
    m.start(np.zeros(3))
    walk(m, [1.0, 2.0])  # L = 2, P = 2
    first = m.finish(steps=3)
    m.start(np.array([2.0, 0.0, 0.0]))
    walk(m, [1.0, 2.0, 3.0, 4.0, 5.0])  # from x = 2: L = 3, P = 5 (not the 7 walked since the start)
    second = m.finish(steps=6)
    assert m.done
    assert first["success"] == 1.0 and first["spl"] == pytest.approx(1.0) and first["start_distance"] == 2.0
    assert second["success"] == 1.0 and second["spl"] == pytest.approx(3.0 / 5.0)
    assert second["soft_spl"] == pytest.approx(3.0 / 5.0) and second["path_length"] == pytest.approx(5.0)
    assert (first["goal_type"], second["goal_type"], second["steps"]) == ("object", "image", 6)
    assert episode_scores([first, second]) == pytest.approx(
        {"task_success": 1.0, "partial_success": 1.0, "spl": 0.8, "soft_spl": 0.8}
    )


def test_success_needs_stop_within_a_quarter_metre():
    m = SubTaskMetrics([NavigationMetrics(line_distance(2.0)), NavigationMetrics(line_distance(0.0))], ["o", "o"])
    m.start(np.zeros(3))
    walk(m, [1.0, 1.7])  # stops 0.3 m short
    short = m.finish(steps=3)
    m.start(np.array([1.7, 0.0, 0.0]))
    walk(m, [1.0, 0.1], stop=False)  # within 0.25 m, but the budget ended it: no STOP
    unstopped = m.finish(steps=2)
    assert short["success"] == 0.0 and short["spl"] == 0.0
    assert short["soft_spl"] == pytest.approx(1 - 0.3 / 2.0)  # P = 1.7 < L = 2: efficiency 1
    assert unstopped["success"] == 0.0
    scores = episode_scores([short, unstopped])
    assert scores["task_success"] == 0.0 and scores["partial_success"] == 0.0


def test_subtasks_run_in_order_only():
    m = SubTaskMetrics([NavigationMetrics(line_distance(1.0))], ["object"])
    with pytest.raises(RuntimeError):
        m.update(np.zeros(3))
    m.start(np.zeros(3))
    with pytest.raises(RuntimeError):
        m.start(np.zeros(3))
    m.finish(1)
    with pytest.raises(RuntimeError):
        m.start(np.zeros(3))


def sub(goal_type: str, success: float, spl: float) -> dict:
    return {"goal_type": goal_type, "success": success, "spl": spl, "soft_spl": spl, "steps": 10}


def line(episode: str, task: str, subtasks: list[dict], agent: str = "a", split: str = "val") -> dict:
    success = float(all(s["success"] for s in subtasks))  # a line's success: every sub-task
    return {
        "episode_id": episode, "scene_id": "s", "split": split, "object_category": "x", "agent": agent, "seed": 0,
        "success": success, "spl": float(np.mean([s["spl"] for s in subtasks])), "soft_spl": 0.0,
        "distance_to_goal": 0.0, "path_length": 1.0, "geodesic_distance": 1.0, "steps": 1, "decisions": 1,
        "extra": {"task": task, "subtasks": subtasks},
    }  # fmt: skip


def test_sg3d_t_sr_needs_every_step():
    lines = [
        line("e1", "sg3d", [sub("description", 1, 0.5), sub("description", 1, 1.0), sub("description", 1, 0.9)]),
        line("e2", "sg3d", [sub("description", 1, 0.4), sub("description", 0, 0.0), sub("description", 1, 0.8)]),
    ]
    (row,) = multigoal_rows(lines)
    assert row.sr == pytest.approx(5 / 6) and row.task_sr == pytest.approx(0.5)
    assert row.spl == pytest.approx((0.5 + 1.0 + 0.9 + 0.4 + 0.0 + 0.8) / 6)
    assert "s-SR" in multigoal_table(lines, fmt="text")


def test_two_runs_of_one_agent_are_not_pooled_into_one_row():
    """The same episode twice for one agent, task and split is refused (two checkpoints' runs read
    together), as `softnav table` refuses it for OVON; other agents' lines of that episode are fine."""
    first = line("e1", "goat", [sub("object", 1, 0.5)], split="val_seen")
    again = line("e1", "goat", [sub("object", 0, 0.0)], split="val_seen")
    with pytest.raises(ValueError, match=r"episode 'e1' appears twice for agent 'a' on goat split 'val_seen'"):
        multigoal_rows([first, again])
    other = line("e1", "goat", [sub("object", 0, 0.0)], agent="b", split="val_seen")
    assert [r.agent for r in multigoal_rows([first, other])] == ["a", "b"]
    assert len(multigoal_rows([first, line("e1", "goat", [sub("object", 0, 0.0)], split="val_unseen")])) == 2


def test_goat_rates_pool_subtasks_and_split_by_goal_type():
    lines = [
        line("e1", "goat", [sub("object", 1, 0.5), sub("image", 0, 0.0)], split="val_seen"),
        line("e2", "goat", [sub("object", 1, 1.0), sub("description", 1, 0.6), sub("image", 1, 0.2),
                            sub("object", 0, 0)],
             "a", "val_seen"),
    ]  # fmt: skip
    (row,) = multigoal_rows(lines)
    assert row.subtasks == 6 and row.sr == pytest.approx(4 / 6)
    assert row.partial == pytest.approx((0.5 + 0.75) / 2)  # per episode, then averaged: not the pooled SR
    assert row.task_sr == 0.0
    assert row.by_type["object"] == (3, pytest.approx(2 / 3), pytest.approx(0.5))
    assert row.by_type["image"] == (2, pytest.approx(0.5), pytest.approx(0.1))
    assert row.by_type["description"] == (1, 1.0, 0.6)


def test_paired_comparison_is_by_episode_on_partial_and_task_success():
    a = [line(f"e{i}", "sg3d", [sub("description", 0, 0.0), sub("description", 1, 0.5)]) for i in range(20)]
    b = [line(f"e{i}", "sg3d", [sub("description", 1, 0.9), sub("description", 1, 0.9)]) for i in range(20)]
    comparison = compare_multigoal(a, b, resamples=1000)
    assert comparison.metrics["sr"].delta == pytest.approx(0.5)
    assert comparison.metrics["task_success"].delta == pytest.approx(1.0)
    assert comparison.metrics["task_success"].p_value < 0.01
