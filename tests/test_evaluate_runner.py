"""The episode runner: resume, one writer, per-id seeding, and surviving real kills."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from softnav.evaluate.results import completed_ids, read_results
from softnav.evaluate.runner import EpisodeFailedError, episode_seed, run_episodes

SCRIPT = Path(__file__).with_name("evaluate_kill_script.py")


def _record(episode_id: str) -> dict:
    return {
        "episode_id": episode_id, "scene_id": "s", "split": "val_seen", "object_category": "chair",
        "success": 1.0, "spl": 0.5, "soft_spl": 0.5, "distance_to_goal": 0.0, "path_length": 1.0,
        "geodesic_distance": 1.0, "steps": 3, "decisions": 1, "agent": "x", "seed": 0,
    }  # fmt: skip


def test_resume_runs_only_missing_ids(tmp_path: Path) -> None:
    out = tmp_path / "r.jsonl"
    calls: list[str] = []

    def worker(eid: str) -> dict:
        calls.append(eid)
        return _record(eid)

    first = run_episodes(["a", "b"], worker, out, workers=1, progress=False)
    second = run_episodes(["a", "b", "c", "d"], worker, out, workers=1, progress=False)
    assert calls == ["a", "b", "c", "d"]
    assert (first.ran, second.already_done, second.ran) == (2, 2, 2)
    assert run_episodes(["d", "a"], worker, out, workers=1, progress=False).ran == 0
    assert completed_ids(out) == {"a", "b", "c", "d"}


def test_worker_failure_names_the_episode_and_keeps_done_lines(tmp_path: Path) -> None:
    out = tmp_path / "r.jsonl"

    def worker(eid: str) -> dict:
        if eid == "bad":
            raise ValueError("boom")
        return _record(eid)

    with pytest.raises(EpisodeFailedError, match=r"episode 'bad' failed(.|\n)*ValueError: boom"):
        run_episodes(["a", "bad", "c"], worker, out, workers=1, progress=False)
    assert completed_ids(out) == {"a"}


def test_record_for_the_wrong_episode_is_refused(tmp_path: Path) -> None:
    with pytest.raises(EpisodeFailedError, match="record for 'zzz' when asked for episode 'a'"):
        run_episodes(["a"], lambda eid: _record("zzz"), tmp_path / "r.jsonl", workers=1, progress=False)


def test_bad_arguments(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"more than once: \['a'\]"):
        run_episodes(["a", "b", "a"], _record, tmp_path / "r.jsonl", progress=False)
    with pytest.raises(ValueError, match="workers must be an integer >= 1"):
        run_episodes(["a"], _record, tmp_path / "r.jsonl", workers=0, progress=False)
    with pytest.raises(TypeError, match="worker must be picklable"):
        run_episodes(["a", "b"], lambda eid: _record(eid), tmp_path / "r.jsonl", workers=2, progress=False)


def test_dead_worker_process_is_an_error_not_a_hang(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(Path(__file__).parent))
    import evaluate_kill_script as script

    with pytest.raises(EpisodeFailedError, match="worker process died"):
        run_episodes(["a", "die", "b", "c"], script.dying_worker, tmp_path / "r.jsonl", workers=2, progress=False)
    assert completed_ids(tmp_path / "r.jsonl") <= {"a", "b", "c"}


def test_failing_worker_init_is_reported(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(Path(__file__).parent))
    import evaluate_kill_script as script

    with pytest.raises(EpisodeFailedError, match=r"worker_init failed(.|\n)*no weights at /nowhere"):
        run_episodes(
            ["a", "b"],
            script.dummy_worker,
            tmp_path / "r.jsonl",
            workers=2,
            worker_init=script.failing_init,
            progress=False,
        )
    assert completed_ids(tmp_path / "r.jsonl") == set()


def test_episode_seed_is_stable() -> None:
    assert episode_seed("ep1") == episode_seed("ep1") != episode_seed("ep2")
    assert episode_seed("ep1", base_seed=1) != episode_seed("ep1")
    assert episode_seed("val_seen_0") == 963941901  # sha256-based: the same in every process and run


def _by_id(path: Path) -> dict[str, dict]:
    return {r["episode_id"]: r for r in read_results(path)}


def _launch(out: Path, n: int, workers: int, env: dict[str, str]) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, str(SCRIPT), str(out), str(n), str(workers)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_for_lines(out: Path, at_least: int, proc: subprocess.Popen, timeout: float = 30.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        lines = out.read_bytes().count(b"\n") if out.exists() else 0
        if lines >= at_least:
            return lines
        assert proc.poll() is None, f"runner exited early: {proc.communicate()}"
        time.sleep(0.02)
    raise AssertionError(f"runner wrote fewer than {at_least} lines in {timeout} s")


def _processes_with_marker(marker: str) -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if marker.encode() in (entry / "environ").read_bytes():
                    pids.append(int(entry.name))
            except OSError:
                continue
    return pids


def _assert_no_survivors(marker: str, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while _processes_with_marker(marker) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _processes_with_marker(marker), "worker processes outlived their killed parent"


def _env(tmp_path: Path, marker: str, sleep: float) -> dict[str, str]:
    init_dir = tmp_path / f"init-{marker}"
    init_dir.mkdir()
    here = str(Path(__file__).parent)
    return {
        **os.environ,
        "EVALUATE_TEST_SLEEP": str(sleep),
        "EVALUATE_TEST_INIT_DIR": str(init_dir),
        "EVALUATE_TEST_MARKER": marker,
        "PYTHONPATH": os.pathsep.join(filter(None, [here, os.environ.get("PYTHONPATH", "")])),
    }


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc to find surviving workers")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_killed_runs_resume_to_exactly_the_requested_lines(tmp_path: Path, sig: signal.Signals) -> None:
    n = 36
    reference = tmp_path / "reference.jsonl"
    serial = _launch(reference, n, 1, _env(tmp_path, uuid.uuid4().hex, 0.0))
    assert serial.wait(timeout=60) == 0, serial.communicate()

    out = tmp_path / "killed.jsonl"
    for stop_after in (4, 14):  # kill twice, at different points
        marker = uuid.uuid4().hex
        env = _env(tmp_path, marker, 0.05)
        proc = _launch(out, n, 2, env)
        _wait_for_lines(out, stop_after, proc)
        proc.send_signal(sig)
        code = proc.wait(timeout=20)
        assert code == (-signal.SIGKILL if sig == signal.SIGKILL else 128 + signal.SIGTERM), proc.communicate()
        _assert_no_survivors(marker)
        assert len(completed_ids(out)) < n, "the run finished before it was killed; the test proves nothing"
        assert len(os.listdir(env["EVALUATE_TEST_INIT_DIR"])) <= 2  # worker_init once per worker process

    marker = uuid.uuid4().hex
    env = _env(tmp_path, marker, 0.0)
    final = _launch(out, n, 2, env)
    stdout, stderr = final.communicate(timeout=60)
    assert final.returncode == 0, stderr
    assert "already done" in stdout

    lines = [line for line in out.read_text().split("\n") if line]
    assert len(lines) == n
    assert len({json.loads(line)["episode_id"] for line in lines}) == n
    assert _by_id(out) == _by_id(reference)  # same content whatever the workers and the kills
    assert len(_by_id(reference)) == n
