"""Every bad input a new user might give the harness gets one line naming it, exit code 2, and
leaves the data that was there as it was (checksums before and after).

Commands run in-process through typer's runner (the same `_Commands` group as the `softnav`
script, so its top-level error handling is what is tested); the random agent with 20 steps on
two micro episodes keeps each run to about a second.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import shutil
import subprocess
import uuid
from pathlib import Path

import numpy as np
import pytest
from conftest import MICRO_OVERRIDES
from typer.testing import CliRunner

from softnav.cli import app
from softnav.config import load_config
from softnav.evaluate.results import ResultsWriter, read_header, read_results
from softnav.sim.benchmark import BenchmarkMismatchError, ensure_benchmark
from softnav.sim.env import SceneStore
from softnav.sim.episode_files import content_path, write_scene_episodes

SETS = [arg for item in [*MICRO_OVERRIDES, "sim.max_steps=20"] for arg in ("--set", item)]


def run(*args: str):
    return CliRunner().invoke(app, [str(a) for a in args])


def eval_args(data_dir: Path, out: Path, *extra: str, agent: str = "random", episodes: int = 2) -> list[str]:
    return [
        "eval", "--agent", agent, "--preset", "micro", *SETS, "--data-dir", str(data_dir), "--split", "val_seen",
        "--episodes", str(episodes), "--workers", "1", "--out", str(out), *extra,
    ]  # fmt: skip


def checksums(*roots: Path) -> dict[str, str]:
    """sha256 of every file under the roots (a file root stands for itself)."""
    out = {}
    for root in roots:
        files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
        for path in files:
            out[str(path)] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def assert_one_line_error(result, *names: str) -> str:
    """Exit 2, no traceback, exactly one `error:` line, which names each of `names`."""
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    assert result.exit_code == 2, result.output
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in result.output, result.output
    for name in names:
        assert name in errors[0], errors[0]
    return errors[0]


@pytest.fixture
def bench(micro_benchmark, tmp_path: Path) -> Path:
    """A private copy of the micro benchmark, free to break."""
    _, data_dir = micro_benchmark
    copy = tmp_path / "bench"
    shutil.copytree(data_dir, copy)
    return copy


@pytest.fixture(scope="module")
def seed1_benchmark(tmp_path_factory: pytest.TempPathFactory) -> Path:
    data_dir = tmp_path_factory.mktemp("bench-seed1")
    ensure_benchmark(data_dir, load_config("micro", MICRO_OVERRIDES, seed=1), progress=False)
    return data_dir


@pytest.fixture
def results(bench: Path, tmp_path: Path) -> Path:
    out = tmp_path / "r.jsonl"
    first = run(*eval_args(bench, out))
    assert first.exit_code == 0, first.output
    return out


# -- results files: never destroy what is not ours ----------------------------------------------


@pytest.mark.parametrize(
    "content",
    [b"Notes for Monday: ask about the lab's GPU quota", bytes(range(256)) * 8],
    ids=["49-bytes-of-text-without-newline", "2-kb-binary"],
)
def test_eval_refuses_an_out_that_is_not_a_results_file(bench: Path, tmp_path: Path, content: bytes) -> None:
    out = tmp_path / "notes.txt"
    out.write_bytes(content)
    before = checksums(out, bench)
    assert_one_line_error(run(*eval_args(bench, out)), str(out), "not a results file")
    assert checksums(out, bench) == before


def test_eval_refuses_an_out_that_is_a_directory(bench: Path, tmp_path: Path) -> None:
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "keep.txt").write_text("mine")
    before = checksums(tmp_path / "runs")
    assert_one_line_error(run(*eval_args(bench, tmp_path / "runs")), "--out", "is a directory")
    assert checksums(tmp_path / "runs") == before


def test_a_second_eval_on_the_same_out_fails_at_once_naming_the_holder(results: Path, bench: Path) -> None:
    before = checksums(results, bench)
    holder = subprocess.Popen(
        ["python", "-c", "import fcntl, os, sys, time\nfd = os.open(sys.argv[1], os.O_RDWR)\n"
         "fcntl.flock(fd, fcntl.LOCK_EX)\nprint('locked', flush=True)\ntime.sleep(60)", str(results)],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "locked"
        result = run(*eval_args(bench, results, episodes=4))
        assert_one_line_error(result, str(results), f"process {holder.pid} is writing")
    finally:
        holder.kill()
        holder.wait()
    assert checksums(results, bench) == before


# -- results files: a resume must be the same run ---------------------------------------------


def test_the_results_header_names_the_run(results: Path) -> None:
    header = read_header(results)
    assert header is not None and header["run"]["agent"] == "random" and header["run"]["seed"] == 0
    assert header["run"]["checkpoint"] is None and len(header["run"]["benchmark"]) == 16
    assert "sim.max_steps=20" in header["about"]["overrides"]


@pytest.mark.parametrize(
    ("extra", "field"),
    [(("--agent", "oracle"), "agent"), (("--set", "sim.max_steps=21"), "config"), (("--split", "val_unseen"), "split")],
)
def test_resuming_with_another_run_is_refused_naming_the_field(results, bench, extra, field) -> None:
    before = checksums(results, bench)
    result = run(*eval_args(bench, results, *extra))  # a repeated option: the last value counts
    message = assert_one_line_error(result, str(results), "holds another run", f"{field} is", "move")
    assert "--out" in message
    assert checksums(results, bench) == before


def test_resuming_with_another_seed_and_benchmark_is_refused(results, bench, seed1_benchmark) -> None:
    before = checksums(results, bench)
    args = [*eval_args(seed1_benchmark, results), "--seed", "1"]
    assert_one_line_error(run(*args), str(results), "seed is 0 there but 1 here", "benchmark is")
    assert checksums(results, bench) == before


def test_a_moved_copy_of_the_benchmark_is_the_same_benchmark(results, bench, tmp_path) -> None:
    moved = tmp_path / "moved"
    shutil.copytree(bench, moved)
    resumed = run(*eval_args(moved, results, episodes=3))
    assert resumed.exit_code == 0, resumed.output
    assert "(2 resumed, 1 run now)" in resumed.stdout


def test_compare_refuses_files_with_the_same_ids_over_other_episodes(results, bench, seed1_benchmark, tmp_path):
    seed1 = tmp_path / "seed1.jsonl"
    assert run(*eval_args(seed1_benchmark, seed1), "--seed", "1").exit_code == 0
    assert {r["episode_id"] for r in read_results(seed1)} == {r["episode_id"] for r in read_results(results)}
    before = checksums(results, seed1)
    assert_one_line_error(run("compare", results, seed1), str(results), str(seed1), "benchmark")
    # the same files without their headers (as written before headers existed): the lines disagree
    legacy = []
    for path in (results, seed1):
        copy = tmp_path / f"legacy-{path.name}"
        copy.write_bytes(b"".join(path.read_bytes().splitlines(keepends=True)[1:]))
        legacy.append(copy)
    message = assert_one_line_error(run("compare", *legacy), "another episode")
    assert "seen-00" in message
    assert checksums(results, seed1) == before


def test_table_on_an_empty_file_names_it(tmp_path: Path) -> None:
    empty = tmp_path / "empty.jsonl"
    empty.write_bytes(b"")
    assert_one_line_error(run("table", empty), str(empty), "no result lines")
    assert empty.read_bytes() == b""


def test_table_reads_a_file_without_header_with_a_one_line_warning(results: Path, tmp_path: Path) -> None:
    legacy = tmp_path / "legacy.jsonl"
    legacy.write_bytes(b"".join(results.read_bytes().splitlines(keepends=True)[1:]))
    shown = run("table", legacy)
    assert shown.exit_code == 0 and "random" in shown.stdout
    assert [line for line in shown.stderr.splitlines() if line] == [
        f"warning: {legacy}: no run header (written before softnav recorded one); its agent, seed and benchmark"
        " cannot be checked"
    ]


def test_table_draws_its_figure_where_asked(results: Path, tmp_path: Path) -> None:
    figure = tmp_path / "figs" / "summary.png"
    shown = run("table", results, "--figure", figure)
    assert shown.exit_code == 0 and f"figure written to {figure}" in shown.stdout and figure.is_file()


# -- episodes checked before they run ----------------------------------------------------------


def _edit_first_episode(bench: Path, scene_id: str, edit) -> Path:
    path = content_path(bench, "val_seen", scene_id)
    with gzip.open(path, "rt") as handle:
        data = json.load(handle)
    edit(data["episodes"][0])
    write_scene_episodes(path, data["episodes"], data["goals_by_category"])
    return path


def _wall_point(bench: Path, scene_id: str) -> list[float]:
    cfg = load_config("micro", MICRO_OVERRIDES)
    scene = SceneStore(bench / "homes", cfg.sim).get(scene_id)
    lo, hi = scene.mesh.bounds
    cells = np.argwhere(~scene.nav.navigable)
    points = scene.nav.grid.cell_to_world(cells, y=0.0)
    inside = (points[:, 0] > lo[0] + 0.5) & (points[:, 0] < hi[0] - 0.5)
    inside &= (points[:, 2] > lo[2] + 0.5) & (points[:, 2] < hi[2] - 0.5)
    return [round(float(v), 4) for v in points[inside][0]]


@pytest.mark.parametrize("case", ["outside-home", "inside-wall", "stale-geodesic"])
def test_a_bad_episode_is_refused_before_any_episode_runs(bench: Path, tmp_path: Path, case: str) -> None:
    expected = {"outside-home": "outside its home", "inside-wall": "not navigable", "stale-geodesic": "recomputed"}
    wall = _wall_point(bench, "seen-001") if case == "inside-wall" else None

    def edit(episode: dict) -> None:
        if case == "outside-home":
            episode["start_position"] = [250.0, 0.0, -250.0]
        elif case == "inside-wall":
            episode["start_position"] = wall
        else:
            episode["info"]["geodesic_distance"] += 2.0

    episode_file = _edit_first_episode(bench, "seen-001", edit)  # the second episode run, after seen-000's
    before = checksums(bench)
    out = tmp_path / "r.jsonl"
    assert_one_line_error(run(*eval_args(bench, out)), str(episode_file), "seen-001-000", expected[case])
    assert not out.exists()  # refused before the first (good) episode ran
    assert checksums(bench) == before


def test_a_missing_scene_file_is_refused_before_any_episode_runs(bench: Path, tmp_path: Path) -> None:
    (bench / "homes" / "seen-001.json").unlink()
    before = checksums(bench)
    out = tmp_path / "r.jsonl"
    message = assert_one_line_error(run(*eval_args(bench, out)), "seen-001-000", "seen-001.json", "does not exist")
    assert str(content_path(bench, "val_seen", "seen-001")) in message
    assert not out.exists() and checksums(bench) == before


def test_a_corrupt_home_file_is_named(bench: Path, tmp_path: Path) -> None:
    (bench / "homes" / "seen-000.json").write_text('{"scene_id": "seen-000", "rooms": [')
    before = checksums(bench)
    assert_one_line_error(run(*eval_args(bench, tmp_path / "r.jsonl")), "seen-000.json", "not a valid home file")
    assert checksums(bench) == before


# -- config values and options -----------------------------------------------------------------


@pytest.mark.parametrize("value", ["0", "-5"])
def test_non_positive_max_steps_is_refused(bench: Path, tmp_path: Path, value: str) -> None:
    before = checksums(bench)
    result = run(*eval_args(bench, tmp_path / "r.jsonl", "--set", f"sim.max_steps={value}"))
    assert_one_line_error(result, f"sim.max_steps = {value}", "positive integer")
    assert not (tmp_path / "r.jsonl").exists() and checksums(bench) == before


def test_non_positive_episodes_is_refused_by_eval_and_by_reproduce_before_training(bench: Path, tmp_path: Path):
    assert_one_line_error(run(*eval_args(bench, tmp_path / "r.jsonl", episodes=0)), "--episodes 0", "positive")
    report = tmp_path / "report"
    result = run("reproduce", "--preset", "micro", *SETS, "--data-dir", bench, "--out", report, "--episodes", "0")
    assert_one_line_error(result, "--episodes 0", "positive")
    assert not report.exists()  # nothing trained, nothing written
    decisions = tmp_path / "decisions"
    result = run(
        "train", "decisions", "--preset", "micro", *SETS, "--data-dir", bench, "--out", decisions, "--episodes", "-1"
    )
    assert_one_line_error(result, "--episodes -1", "positive")
    assert not decisions.exists()


def test_an_empty_preset_file_is_named(tmp_path: Path) -> None:
    empty = tmp_path / "mine.yaml"
    empty.write_text("# nothing yet\n")
    assert_one_line_error(run("generate", "--preset", empty), str(empty), "empty")
    assert empty.read_text() == "# nothing yet\n"


def test_a_checkpoint_for_an_agent_that_reads_none_is_refused(bench: Path, tmp_path: Path) -> None:
    (tmp_path / "ckpt").mkdir()
    (tmp_path / "ckpt" / "notes.txt").write_text("trained last week")
    before = checksums(tmp_path / "ckpt", bench)
    result = run(*eval_args(bench, tmp_path / "r.jsonl", "--checkpoint", tmp_path / "ckpt", agent="oracle"))
    assert_one_line_error(result, "--checkpoint", "'oracle' reads no checkpoint")
    assert checksums(tmp_path / "ckpt", bench) == before and not (tmp_path / "r.jsonl").exists()


@pytest.mark.parametrize(("encoder", "expected"), [(False, "no encoder/"), (True, "no scene encoder there")])
def test_softnav_with_a_checkpoint_without_encoder_is_refused(bench: Path, tmp_path: Path, encoder, expected) -> None:
    (tmp_path / "ckpt" / "policy").mkdir(parents=True)
    if encoder:
        (tmp_path / "ckpt" / "encoder").mkdir()  # there, but empty: refused here, not in every worker
    (tmp_path / "ckpt" / "policy" / "policy_config.json").write_text("{}")
    before = checksums(tmp_path / "ckpt", bench)
    result = run(*eval_args(bench, tmp_path / "r.jsonl", "--checkpoint", tmp_path / "ckpt", agent="softnav"))
    assert_one_line_error(result, f"--checkpoint {tmp_path / 'ckpt'}", expected)
    assert checksums(tmp_path / "ckpt", bench) == before and not (tmp_path / "r.jsonl").exists()


# -- the benchmark directory -------------------------------------------------------------------


def test_a_benchmark_of_another_configuration_is_named(bench: Path, tmp_path: Path) -> None:
    before = checksums(bench)
    result = run(*eval_args(bench, tmp_path / "r.jsonl", "--set", "dataset.episodes_per_home=4"))
    assert_one_line_error(result, str(bench), "another configuration")
    assert checksums(bench) == before


def test_a_data_dir_that_is_a_file_is_named(tmp_path: Path) -> None:
    not_dir = tmp_path / "bench.tar"
    not_dir.write_bytes(b"\0" * 100)
    assert_one_line_error(run(*eval_args(not_dir, tmp_path / "r.jsonl")), f"--data-dir {not_dir}", "is a file")
    assert not_dir.read_bytes() == b"\0" * 100


def test_a_corrupt_manifest_is_named(bench: Path, tmp_path: Path) -> None:
    (bench / "MANIFEST.json").write_text('{"identity": {"seed": 0,')
    before = checksums(bench)
    assert_one_line_error(run(*eval_args(bench, tmp_path / "r.jsonl")), str(bench / "MANIFEST.json"), "not valid JSON")
    assert checksums(bench) == before


def test_debug_shows_the_traceback(tmp_path: Path) -> None:
    not_dir = tmp_path / "bench.tar"
    not_dir.write_bytes(b"x")
    result = run("--debug", *eval_args(not_dir, tmp_path / "r.jsonl"))
    assert isinstance(result.exception, BenchmarkMismatchError)


# -- read-only output directories (a read-only tmpfs: needs root) -------------------------------


@pytest.fixture
def read_only_dir(tmp_path: Path):
    path = tmp_path / f"ro-{uuid.uuid4().hex[:6]}"
    path.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(path)], capture_output=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a read-only tmpfs here ({mounted.stderr.decode().strip() or 'not root'})")
    yield path
    subprocess.run(["umount", str(path)], check=True)


def test_read_only_output_directories_are_named(bench: Path, read_only_dir: Path) -> None:
    before = checksums(bench)
    out = read_only_dir / "r.jsonl"
    assert_one_line_error(run(*eval_args(bench, out)), str(out), "Read-only file system")
    encoder = read_only_dir / "encoder"
    result = run("train", "encoder", "--preset", "micro", *SETS, "--data-dir", bench, "--out", encoder)
    assert_one_line_error(result, str(encoder), "Read-only file system")
    report = read_only_dir / "report"
    result = run("reproduce", "--preset", "micro", *SETS, "--data-dir", bench, "--out", report, "--episodes", "1")
    assert_one_line_error(result, str(report), "Read-only file system")
    assert checksums(bench) == before


def test_writer_identity_is_what_eval_writes(results: Path) -> None:
    """A writer opened with the file's own identity resumes it: the header is all a run needs."""
    with ResultsWriter.open(results, read_header(results)["run"]) as writer:
        assert len(writer.done_ids) == 2
