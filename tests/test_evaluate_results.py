"""Results files: whole lines only, clear errors, torn tails dropped, duplicates refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from softnav.evaluate.results import (
    ResultsFileError,
    TornLineWarning,
    append_result,
    completed_ids,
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


def test_torn_tail_with_no_newline_at_all_is_cut_whole(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    path.write_text('{"episode_id": "ep0"' + " " * 5000)  # longer than one read block
    with pytest.warns(TornLineWarning):
        append_result(path, make_record("ep0"))
    assert [r["episode_id"] for r in read_results(path)] == ["ep0"]


def test_duplicate_episode_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    for eid in ("ep0", "ep1", "ep0"):
        append_result(path, make_record(eid))
    with pytest.raises(ResultsFileError, match=r"line 3: episode_id 'ep0' already appears on line 1"):
        read_results(path)


def test_missing_file(tmp_path: Path) -> None:
    assert completed_ids(tmp_path / "none.jsonl") == set()
    with pytest.raises(FileNotFoundError, match=r"none\.jsonl does not exist"):
        read_results(tmp_path / "none.jsonl")


def test_select_by_split() -> None:
    records = [make_record("a", split="val_seen"), make_record("b", split="val_unseen")]
    assert [r["episode_id"] for r in select(records, split="val_unseen")] == ["b"]
    assert len(select(records, agent="softnav")) == 2
    assert set(RESULT_FIELDS) <= set(records[0])
