"""`softnav generate --task` and `softnav eval --task` as a user runs them, and their one-line errors."""

from __future__ import annotations

import subprocess
import sys

from conftest import MICRO_OVERRIDES

TASK_SETS = [*MICRO_OVERRIDES, "multigoal.goat_episodes_per_home=1", "multigoal.sg3d_episodes_per_home=2"]


def softnav(*args: str) -> subprocess.CompletedProcess:
    sets = [arg for item in TASK_SETS for arg in ("--set", item)]
    command = [sys.executable, "-m", "softnav.cli", *args, "--preset", "micro", *sets]
    return subprocess.run(command, capture_output=True, text=True, timeout=600)


def test_generate_and_eval_a_task(micro_benchmark, tmp_path):
    _, data_dir = micro_benchmark
    done = softnav("generate", "--task", "sg3d", "--data-dir", str(data_dir))
    assert done.returncode == 0, done.stderr
    assert (data_dir / "sg3d" / "val" / "content").is_dir() and "sg3d benchmark ready" in done.stdout
    out = tmp_path / "r.jsonl"
    args = ["eval", "--task", "sg3d", "--agent", "oracle", "--split", "val", "--episodes", "2", "--workers", "1"]
    ran = softnav(*args, "--data-dir", str(data_dir), "--out", str(out), "--set", "sim.renderer=embree")
    assert ran.returncode == 0, ran.stderr
    assert "s-SR" in ran.stdout and "t-SR" in ran.stdout and "2 episodes in" in ran.stdout
    table = subprocess.run([sys.executable, "-m", "softnav.cli", "table", str(out)], capture_output=True, text=True)
    assert table.returncode == 0 and "s-SR" in table.stdout


def test_bad_task_or_split_is_one_line(micro_benchmark, tmp_path):
    _, data_dir = micro_benchmark
    bad = softnav("eval", "--task", "goal", "--agent", "oracle", "--data-dir", str(data_dir))
    assert bad.returncode == 2 and bad.stderr.strip().splitlines() == [
        "error: --task 'goal': expected one of ovon, goat, sg3d"
    ]
    wrong = softnav("eval", "--task", "sg3d", "--agent", "oracle", "--split", "val_unseen", "--data-dir", str(data_dir),
                    "--out", str(tmp_path / "x.jsonl"))  # fmt: skip
    assert wrong.returncode == 2 and "unknown split 'val_unseen'" in wrong.stderr
    assert len(wrong.stderr.strip().splitlines()) == 1
