"""Results files: whole lines only, clear errors, torn tails dropped, duplicates refused; the run
header, the one locked writer, and files that are not ours left untouched."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from softnav.evaluate.results import (
    LegacyResultsWarning,
    ResultsFileError,
    ResultsFileLockedError,
    ResultsWriter,
    RunMismatchError,
    TornLineWarning,
    append_result,
    completed_ids,
    encode_record,
    read_header,
    read_results,
    select,
    validate_record,
)
from softnav.types import RESULT_FIELDS, EpisodeResult


def make_record(episode_id: str, success: float = 1.0, spl: float = 0.5, split: str = "val_seen") -> dict:
    return EpisodeResult(
        episode_id=episode_id,
        scene_id="scene0",
        split=split,
        object_category="chair",
        success=success,
        spl=spl,
        soft_spl=max(spl, 0.2),
        distance_to_goal=0.1,
        path_length=4.0,
        geodesic_distance=3.0,
        steps=40,
        decisions=3,
        agent="softnav",
        seed=0,
    ).to_json_dict()


def test_append_then_read_round_trips(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "results.jsonl"
    records = [make_record(f"ep{i}", success=float(i % 2), spl=0.1 * i) for i in range(5)]
    for record in records:
        append_result(path, record)
    assert read_results(path) == records
    assert completed_ids(path) == {f"ep{i}" for i in range(5)}
    assert path.read_bytes().count(b"\n") == 5


def test_numpy_scalars_are_written_as_plain_numbers(tmp_path: Path) -> None:
    record = make_record("ep0")
    record["steps"] = np.int64(12)
    record["spl"] = np.float32(0.25)
    append_result(tmp_path / "r.jsonl", record)
    (back,) = read_results(tmp_path / "r.jsonl")
    assert back["steps"] == 12 and isinstance(back["steps"], int)
    assert back["spl"] == pytest.approx(0.25)


def test_missing_field_names_file_line_and_field(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    good, bad = make_record("ep0"), make_record("ep1")
    del bad["soft_spl"]
    path.write_text(json.dumps(good) + "\n" + json.dumps(bad) + "\n")
    with pytest.raises(ResultsFileError, match=r"r\.jsonl line 2: missing field\(s\) soft_spl"):
        read_results(path)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("success", 0.5, "success must be 0 or 1"),
        ("spl", 1.5, r"spl must be a number in \[0, 1\]"),
        ("steps", 3.0, "steps must be an integer"),
        ("steps", True, "steps must be an integer"),
        ("episode_id", "", "episode_id must be a non-empty string"),
        ("path_length", -1.0, "path_length must be a finite number >= 0"),
    ],
)
def test_bad_values_are_refused(field: str, value: object, message: str) -> None:
    record = make_record("ep0")
    record[field] = value
    with pytest.raises(ResultsFileError, match=message):
        validate_record(record, where="x")


def test_append_refuses_an_incomplete_record_and_writes_nothing(tmp_path: Path) -> None:
    record = make_record("ep0")
    del record["agent"]
    with pytest.raises(ResultsFileError, match="missing field"):
        append_result(tmp_path / "r.jsonl", record)
    assert not (tmp_path / "r.jsonl").exists()


def test_invalid_json_in_the_middle_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    path.write_text(json.dumps(make_record("ep0")) + "\n{not json\n" + json.dumps(make_record("ep1")) + "\n")
    with pytest.raises(ResultsFileError, match="line 2: not valid JSON"):
        read_results(path)


def test_truncated_last_line_is_dropped_with_a_warning(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    append_result(path, make_record("ep0"))
    append_result(path, make_record("ep1"))
    whole = json.dumps(make_record("ep2"))
    with path.open("a") as f:
        f.write(whole[: len(whole) // 2])  # a kill mid-write
    with pytest.warns(TornLineWarning, match="partial last line"):
        records = read_results(path)
    assert [r["episode_id"] for r in records] == ["ep0", "ep1"]


def test_a_complete_object_without_its_newline_still_counts_as_torn(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    path.write_text(json.dumps(make_record("ep0")) + "\n" + json.dumps(make_record("ep1")))
    with pytest.warns(TornLineWarning):
        assert completed_ids(path) == {"ep0"}


def test_append_after_a_torn_tail_cuts_it_first(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    append_result(path, make_record("ep0"))
    with path.open("a") as f:
        f.write('{"episode_id": "ep1", "sce')
    with pytest.warns(TornLineWarning):
        append_result(path, make_record("ep1"))
    assert [r["episode_id"] for r in read_results(path)] == ["ep0", "ep1"]


def test_a_partial_line_with_no_whole_line_before_it_is_not_ours_and_is_kept(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    path.write_text('{"episode_id": "ep0"' + " " * 5000)  # longer than one read block
    before = path.read_bytes()
    with pytest.raises(ResultsFileError, match=r"r\.jsonl: not a results file \(5020 bytes, no newline"):
        append_result(path, make_record("ep0"))
    assert path.read_bytes() == before


def test_duplicate_episode_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    path.write_text("".join(json.dumps(make_record(eid)) + "\n" for eid in ("ep0", "ep1", "ep0")))
    with pytest.raises(ResultsFileError, match=r"line 3: episode_id 'ep0' already appears on line 1"):
        read_results(path)
    with pytest.raises(ResultsFileError, match="already holds episode 'ep1'"):
        append_result(tmp_path / "r2.jsonl", make_record("ep1"))
        append_result(tmp_path / "r2.jsonl", make_record("ep1"))


def test_missing_file(tmp_path: Path) -> None:
    assert completed_ids(tmp_path / "none.jsonl") == set()
    with pytest.raises(FileNotFoundError, match=r"none\.jsonl does not exist"):
        read_results(tmp_path / "none.jsonl")


def test_select_by_split() -> None:
    records = [make_record("a", split="val_seen"), make_record("b", split="val_unseen")]
    assert [r["episode_id"] for r in select(records, split="val_unseen")] == ["b"]
    assert len(select(records, agent="softnav")) == 2
    assert set(RESULT_FIELDS) <= set(records[0])


# -- the run header and the one writer --------------------------------------------------------

IDENTITY = {"agent": "softnav", "split": "val_seen", "seed": 0, "checkpoint": "c0", "benchmark": "b0", "config": "f0"}


def test_a_new_file_starts_with_the_header_and_result_lines_stay_as_before(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    with ResultsWriter.open(path, IDENTITY, {"preset": "micro"}) as writer:
        writer.append(make_record("ep0"))
    first, second = path.read_bytes().split(b"\n")[:2]
    assert json.loads(first) == {"results_header": 1, "run": IDENTITY, "about": {"preset": "micro"}}
    assert second + b"\n" == encode_record(make_record("ep0"))[1]  # the same bytes as a headerless file's line
    assert read_header(path)["run"] == IDENTITY
    assert read_results(path) == [make_record("ep0")]
    with ResultsWriter.open(path, IDENTITY) as writer:  # resumed by the same run
        assert writer.done_ids == {"ep0"}


@pytest.mark.parametrize("field", ["agent", "split", "seed", "checkpoint", "benchmark", "config"])
def test_appending_another_run_is_refused_naming_the_field(tmp_path: Path, field: str) -> None:
    path = tmp_path / "r.jsonl"
    with ResultsWriter.open(path, IDENTITY) as writer:
        writer.append(make_record("ep0"))
    before = path.read_bytes()
    other = {**IDENTITY, field: 1 if field == "seed" else "other"}
    with pytest.raises(RunMismatchError, match=rf"holds another run \({field} is .* there but .* here.*move .* aside"):
        ResultsWriter.open(path, other)
    assert path.read_bytes() == before


def test_a_file_without_header_is_read_with_a_warning_but_not_resumed(tmp_path: Path) -> None:
    path = tmp_path / "old.jsonl"
    path.write_text(json.dumps(make_record("ep0")) + "\n")
    before = path.read_bytes()
    with pytest.warns(LegacyResultsWarning, match="no run header"):
        assert completed_ids(path) == {"ep0"}
    with pytest.raises(RunMismatchError, match=r"old\.jsonl: no run header .* cannot be checked"):
        ResultsWriter.open(path, IDENTITY)
    assert path.read_bytes() == before


@pytest.mark.parametrize(
    "content",
    [b"meeting notes: buy milk, call Anna, fix the bike", bytes(range(256)) * 8, b"just some text\n", b"\n\n"],
    ids=["text-without-newline", "binary-2kb", "text-line", "blank-lines"],
)
def test_a_file_that_is_not_results_is_refused_and_left_untouched(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "notes.txt"
    path.write_bytes(content)
    with pytest.raises(ResultsFileError, match=r"notes\.txt"):
        ResultsWriter.open(path, IDENTITY)
    with pytest.raises(ResultsFileError, match=r"notes\.txt"):
        append_result(path, make_record("ep0"))
    assert path.read_bytes() == content


def test_a_torn_line_after_the_header_is_dropped_with_its_byte_count(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    ResultsWriter.open(path, IDENTITY).close()
    with path.open("a") as handle:
        handle.write('{"episode_id": "ep0", "sc')  # 25 bytes of a killed write
    with pytest.warns(TornLineWarning, match="partial last line of 25 bytes"):
        writer = ResultsWriter.open(path, IDENTITY)
    with writer:
        writer.append(make_record("ep0"))
    assert read_results(path) == [make_record("ep0")]


def test_a_record_of_another_run_is_refused_by_the_writer(tmp_path: Path) -> None:
    writer = ResultsWriter.open(tmp_path / "r.jsonl", IDENTITY)
    with writer, pytest.raises(ResultsFileError, match="seed 3 is not this run's 0"):
        writer.append({**make_record("ep0"), "seed": 3})


def test_a_second_writer_fails_at_once_naming_the_holder(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    with ResultsWriter.open(path, IDENTITY) as writer:
        writer.append(make_record("ep0"))
        before = path.read_bytes()
        holder = subprocess.Popen(  # another process holds the lock, as a running `softnav eval` does
            [sys.executable, "-c", HOLD_LOCK, str(path)], stdout=subprocess.PIPE, text=True
        )
        writer.close()
        try:
            assert holder.stdout.readline().strip() == "locked"
            with pytest.raises(ResultsFileLockedError, match=rf"process {holder.pid} is writing this results file"):
                ResultsWriter.open(path, IDENTITY)
        finally:
            holder.kill()
            holder.wait()
    assert path.read_bytes() == before
    ResultsWriter.open(path, IDENTITY).close()  # the kernel dropped the dead holder's lock


HOLD_LOCK = """
import fcntl, os, sys, time
fd = os.open(sys.argv[1], os.O_RDWR)
fcntl.flock(fd, fcntl.LOCK_EX)
print("locked", flush=True)
time.sleep(60)
"""


def test_a_directory_is_not_a_results_file(tmp_path: Path) -> None:
    with pytest.raises(ResultsFileError, match="is a directory; expected a results file"):
        ResultsWriter.open(tmp_path, IDENTITY)
    with pytest.raises(ResultsFileError, match="is a directory; expected a results file"):
        read_results(tmp_path)
