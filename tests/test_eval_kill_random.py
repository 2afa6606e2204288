"""`softnav eval` SIGKILLed at random moments and resumed: every time, the file ends with exactly
the requested lines, each once, byte for byte those of a run that was never killed; and a run
that fills the disk stops with one line, keeps its earlier lines, and resumes once there is room."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from softnav.config import load_config
from softnav.evaluate.results import read_header, read_results
from softnav.sim.benchmark import ensure_benchmark

HERE = Path(__file__).parent
N = 6
# one micro home with twelve episodes: a run's setup builds one home, and twelve lines are more
# than one 4 KiB page of the disk-full test holds
BENCHMARK = [
    "dataset.homes={train: 0, val_seen: 1, val_seen_synonyms: 0, val_unseen: 0}",
    "dataset.episodes_per_home=12",
]


@pytest.fixture(scope="module")
def one_home(tmp_path_factory: pytest.TempPathFactory) -> Path:
    data_dir = tmp_path_factory.mktemp("one-home")
    ensure_benchmark(data_dir, load_config("micro", BENCHMARK), progress=False)
    return data_dir


def eval_args(data_dir: Path, episodes: int = N, max_steps: int = 12) -> list[str]:
    sets = [arg for item in [*BENCHMARK, f"sim.max_steps={max_steps}"] for arg in ("--set", item)]
    return [
        "eval", "--agent", "random", "--preset", "micro", *sets, "--data-dir", str(data_dir), "--split", "val_seen",
        "--episodes", str(episodes), "--workers", "1",
    ]  # fmt: skip


def _env() -> dict[str, str]:
    path = os.pathsep.join(filter(None, [str(HERE.parent), str(HERE), os.environ.get("PYTHONPATH", "")]))
    return {**os.environ, "PYTHONPATH": path, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


@pytest.mark.skipif(not hasattr(os, "fork"), reason="forks each `softnav eval` run from a warm process")
def test_twenty_randomly_killed_evals_each_resume_to_exactly_n_lines(one_home: Path, tmp_path: Path) -> None:
    # 48 steps an episode: long enough that a kill can land between two lines on a fast renderer
    spec = {"args": eval_args(one_home, max_steps=48), "dir": str(tmp_path), "trials": 20, "seed": 0}
    done = subprocess.run(
        [sys.executable, str(HERE / "eval_kill_random_script.py"), json.dumps(spec)],
        capture_output=True, text=True, timeout=600, env=_env(),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    reference = Path(summary["reference"]).read_bytes()
    assert len(read_results(summary["reference"])) == N and len(summary["line_times"]) == N + 1  # header + N
    for trial in summary["trials"]:
        assert trial["resumed_code"] == 0, trial
        records = read_results(trial["out"])
        assert len(records) == N and len({r["episode_id"] for r in records}) == N, trial
        assert Path(trial["out"]).read_bytes() == reference, trial  # same header and lines, none twice
    killed = [t for t in summary["trials"] if t["killed_code"] == -9]
    mid_run = [t for t in killed if 1 < t["lines_at_kill"] < N + 1]  # after the header and a line, before the end
    before_any = [t for t in killed if t["lines_at_kill"] == 0]
    assert len(killed) >= 12, summary  # most kills landed in running processes, not finished ones
    assert len(mid_run) >= 5 and before_any, summary  # at different stages of a run


# -- out of disk space: a small tmpfs ----------------------------------------------------------


@pytest.fixture
def small_tmpfs(tmp_path: Path):
    path = tmp_path / f"tmpfs-{uuid.uuid4().hex[:6]}"
    path.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(path)], capture_output=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({mounted.stderr.decode().strip() or 'needs root'})")
    yield path
    subprocess.run(["umount", str(path)], check=True)


def _cli(args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "softnav.cli", *args], capture_output=True, text=True, env=_env())


def test_a_full_disk_stops_the_run_with_one_line_and_it_resumes(one_home: Path, small_tmpfs: Path, tmp_path) -> None:
    args = eval_args(one_home, episodes=12)
    reference = tmp_path / "reference.jsonl"
    assert _cli([*args, "--out", str(reference)]).returncode == 0
    out = small_tmpfs / "r.jsonl"
    first = _cli([*eval_args(one_home, episodes=1), "--out", str(out)])
    assert first.returncode == 0, first.stderr
    filler = small_tmpfs / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT)
    try:  # take every free page of the tmpfs
        while os.write(fd, b"\0" * 4096):
            pass
    except OSError:
        pass
    finally:
        os.close(fd)
    kept = out.read_bytes()

    full = _cli([*args, "--out", str(out)])
    errors = [line for line in full.stderr.splitlines() if line.startswith("error:")]
    assert full.returncode == 2 and len(errors) == 1 and "Traceback" not in full.stderr, full.stderr
    assert str(out) in errors[0] and "No space left on device" in errors[0] and "rerun to resume" in errors[0]
    written = out.read_bytes()
    assert written.startswith(kept) and written.endswith(b"\n")  # earlier lines intact, no torn tail
    assert 1 < len(read_results(out)) < 12  # some lines fitted, not all

    filler.unlink()
    resumed = _cli([*args, "--out", str(out)])
    assert resumed.returncode == 0, resumed.stderr
    assert out.read_bytes() == reference.read_bytes()
    assert read_header(out)["run"]["agent"] == "random"
