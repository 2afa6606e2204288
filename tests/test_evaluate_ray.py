"""`--backend ray`: the same planned episodes on local Ray actors give the process pool's lines."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from conftest import MICRO_OVERRIDES

from softnav.config import load_config
from softnav.evaluate.evaluation import evaluate, plan_eval
from softnav.evaluate.results import read_header


def _plan(data_dir: Path, out: Path, backend: str, episodes: int = 3, workers: int = 2):
    overrides = [*MICRO_OVERRIDES, f"eval.backend={backend}"]
    cfg = load_config("micro", overrides, seed=0)
    return plan_eval(cfg, "micro", overrides, data_dir, "val_seen", "nearest-frontier", episodes, out, workers)


def _lines(path: Path) -> dict[str, str]:
    """Result lines by episode id; the run header (first record) is compared separately."""
    records = [(json.loads(line), line) for line in path.read_text().splitlines() if line.strip()]
    return {record["episode_id"]: line for record, line in records if "episode_id" in record}


@pytest.mark.slow
def test_ray_backend_gives_the_process_pools_lines_and_resumes(micro_benchmark, tmp_path):
    pytest.importorskip("ray", reason="the ray extra is not installed (pip install -e '.[ray]')")
    _, data_dir = micro_benchmark
    pool_report, _ = evaluate(_plan(data_dir, tmp_path / "pool.jsonl", "process"), progress=False)
    # a first Ray run of two episodes, then a resume to three: the driver writes, as with the pool
    evaluate(_plan(data_dir, tmp_path / "ray.jsonl", "ray", episodes=2), progress=False)
    ray_report, _ = evaluate(_plan(data_dir, tmp_path / "ray.jsonl", "ray"), progress=False)
    assert pool_report.ran == 3
    assert (ray_report.already_done, ray_report.ran) == (2, 1)
    assert _lines(tmp_path / "ray.jsonl") == _lines(tmp_path / "pool.jsonl")
    # where the episodes ran is not part of a run's identity: either backend resumes the other's file
    assert read_header(tmp_path / "ray.jsonl")["run"] == read_header(tmp_path / "pool.jsonl")["run"]
    import ray

    assert not ray.is_initialized(), "the local Ray this run started is shut down after it"


def test_unknown_backend_is_refused_by_name(micro_benchmark, tmp_path):
    _, data_dir = micro_benchmark
    with pytest.raises(ValueError, match=r"eval\.backend 'dask': expected one of process, ray"):
        _plan(data_dir, tmp_path / "x.jsonl", "dask")


def test_without_ray_installed_the_cli_says_how_to_install_it(micro_benchmark, tmp_path):
    """Simulates a machine without the ray package (sys.modules entry None makes `import ray` fail)."""
    import subprocess

    _, data_dir = micro_benchmark
    script = (
        "import sys; sys.modules['ray'] = None; from softnav.cli import main; sys.argv = ['softnav'] + sys.argv[1:];"
        " main()"
    )
    sets = [arg for item in MICRO_OVERRIDES for arg in ("--set", item)]
    command = [
        sys.executable, "-c", script, "eval", "--agent", "oracle", "--preset", "micro", *sets,
        "--data-dir", str(data_dir), "--episodes", "1", "--backend", "ray", "--out", str(tmp_path / "r.jsonl"),
    ]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2
    assert 'pip install -e ".[ray]"' in done.stderr and "Traceback" not in done.stderr
    assert not (tmp_path / "r.jsonl").exists()
