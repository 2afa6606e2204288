"""`softnav eval` as a user runs it: a real subprocess, a real SIGKILL, a resume, determinism."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import MICRO_OVERRIDES

from softnav.evaluate.results import read_results


def eval_command(data_dir: Path, out: Path, agent: str, episodes: int, workers: int) -> list[str]:
    sets = [arg for item in MICRO_OVERRIDES for arg in ("--set", item)]
    return [
        sys.executable, "-m", "softnav.cli", "eval", "--agent", agent, "--preset", "micro", *sets,
        "--data-dir", str(data_dir), "--split", "val_seen", "--episodes", str(episodes),
        "--seed", "0", "--workers", str(workers), "--out", str(out),
    ]  # fmt: skip


def lines_of(path: Path) -> dict[str, str]:
    """Result lines by episode id (the header, the first line, left out)."""
    return {json.loads(line)["episode_id"]: line for line in path.read_text().splitlines()[1:] if line.strip()}


@pytest.mark.slow
def test_killed_eval_resumes_to_exactly_the_requested_episodes(micro_benchmark, tmp_path):
    _, data_dir = micro_benchmark
    out = tmp_path / "killed.jsonl"
    command = eval_command(data_dir, out, "nearest-frontier", episodes=4, workers=2)
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and (not out.exists() or out.read_bytes().count(b"\n") < 2):
        time.sleep(0.2)  # the header, then a first result line
    assert out.exists() and out.read_bytes().count(b"\n") >= 2, "no episode finished before the deadline"
    os.killpg(process.pid, signal.SIGKILL)  # the whole group: parent and workers, mid-run
    process.wait()
    interrupted = len(read_results(out))
    assert 1 <= interrupted <= 4
    finished = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert finished.returncode == 0, finished.stderr
    records = read_results(out)
    assert sorted(r["episode_id"] for r in records) == sorted({r["episode_id"] for r in records})
    assert len(records) == 4
    assert f"{interrupted} resumed" in finished.stdout

    # the same command from scratch, in one process, gives the same lines
    clean = tmp_path / "clean.jsonl"
    again = subprocess.run(eval_command(data_dir, clean, "nearest-frontier", 4, 1), capture_output=True, timeout=600)
    assert again.returncode == 0, again.stderr
    assert lines_of(clean) == lines_of(out)


def test_eval_reports_bad_input_without_a_traceback(micro_benchmark, tmp_path):
    _, data_dir = micro_benchmark
    bad_agent = subprocess.run(
        eval_command(data_dir, tmp_path / "x.jsonl", "genius", 1, 1), capture_output=True, text=True
    )
    assert bad_agent.returncode == 2 and "unknown agent 'genius'" in bad_agent.stderr
    assert "Traceback" not in bad_agent.stderr
    too_many = subprocess.run(
        eval_command(data_dir, tmp_path / "y.jsonl", "oracle", 999, 1), capture_output=True, text=True
    )
    assert too_many.returncode == 2 and "has only" in too_many.stderr


def test_eval_runs_only_the_homes_named_by_scenes(micro_benchmark, tmp_path):
    """`--scenes` runs every episode of the named homes and nothing else (the learning study's
    held-out train homes); a home the split does not have is refused in one line."""
    from softnav.sim.benchmark import load_episodes

    _, data_dir = micro_benchmark
    episodes = load_episodes(data_dir, "val_seen")
    home = sorted({e.scene_id for e in episodes})[0]
    command = [arg for arg in eval_command(data_dir, tmp_path / "h.jsonl", "oracle", 1, 1) if arg]
    at = command.index("--episodes")
    del command[at : at + 2]  # every episode of the home
    done = subprocess.run([*command, "--scenes", home], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert sorted(r["episode_id"] for r in read_results(tmp_path / "h.jsonl")) == sorted(
        e.episode_id for e in episodes if e.scene_id == home
    )
    unknown = subprocess.run([*command, "--scenes", "no-such-home"], capture_output=True, text=True, timeout=600)
    assert unknown.returncode == 2
    assert "--scenes: ['no-such-home']: expected homes of split 'val_seen'" in unknown.stderr
    assert "Traceback" not in unknown.stderr
