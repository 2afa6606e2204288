"""`softnav compare` end to end on result files whose answer is known."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from softnav.cli import app
from softnav.evaluate.results import append_result


def write_run(path, successes, spls):
    for i, (success, spl) in enumerate(zip(successes, spls, strict=True)):
        append_result(path, {
            "episode_id": f"ep{i:03d}", "scene_id": "s", "split": "val_seen", "object_category": "bed",
            "success": success, "spl": spl, "soft_spl": spl, "distance_to_goal": 0.1, "path_length": 5.0,
            "geodesic_distance": 4.0, "steps": 100, "decisions": 5, "agent": path.stem, "seed": 0,
        })  # fmt: skip


def test_compare_json_finds_a_clear_improvement(tmp_path):
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    write_run(a, [1] * 20 + [0] * 40, [0.5] * 20 + [0.0] * 40)
    write_run(b, [1] * 50 + [0] * 10, [0.6] * 50 + [0.0] * 10)
    result = CliRunner().invoke(app, ["compare", str(a), str(b), "--json", "--resamples", "2000"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert set(data["sr"]) >= {"mean_a", "mean_b", "ci_a", "ci_b", "delta", "delta_ci", "p_value"}
    assert data["sr"]["mean_a"] == 20 / 60 and data["sr"]["mean_b"] == 50 / 60
    assert abs(data["sr"]["delta"] - 0.5) < 1e-9 and data["sr"]["delta_ci"][0] > 0.3
    assert data["sr"]["p_value"] < 0.001 and data["spl"]["p_value"] < 0.001
    assert data["shared_successes"] == 20 and data["only_b"] == 30 and data["only_a"] == 0


def test_compare_refuses_runs_over_different_episodes(tmp_path):
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    write_run(a, [1, 0, 1], [0.5, 0, 0.5])
    write_run(b, [1, 0], [0.5, 0])
    result = CliRunner().invoke(app, ["compare", str(a), str(b)])
    assert result.exit_code == 2
    assert "ep002" in result.output and "missing" in result.output
