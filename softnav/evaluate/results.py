"""Results files: one JSON line per episode, appended as each episode finishes (DESIGN.md §3).

The file is the only record of a run: aggregates are recomputed from it, and a resumed run
reads it to know what is done. So a line counts only once it is whole (ends in a newline): a
kill mid-write leaves a torn tail, which the reader drops with a warning and the next append
cuts off before writing. Anything else that is wrong (a bad field, a duplicate episode) is an
error naming the file and line, because counting it would give a silently wrong aggregate.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from softnav.types import RESULT_FIELDS

# Expected type of each required field. Rates are numbers; counts are ints; bools are not ints here.
_STRINGS = ("episode_id", "scene_id", "split", "object_category", "agent")
_INTS = ("steps", "decisions", "seed")
_UNIT_INTERVAL = ("spl", "soft_spl")
_NON_NEGATIVE = ("distance_to_goal", "path_length", "geodesic_distance")
# Fields a line may leave null when its source did not record them (an imported run of another
# system has no soft_spl or path_length); tables show such a metric as unknown, never as 0.
# The identity of the episode and its success are always known.
NULLABLE = (*_INTS, *_UNIT_INTERVAL, *_NON_NEGATIVE)


class ResultsFileError(ValueError):
    """A results file (or a record meant for one) does not hold what DESIGN.md §3 requires."""


class TornLineWarning(UserWarning):
    """The file ended in a partial line (a run was killed mid-write); it was not counted."""


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def validate_record(record: Any, where: str = "record") -> None:
    """Raise `ResultsFileError` unless `record` carries every RESULT_FIELD with a sane value.

    `where` names the place for the message, e.g. ``"results.jsonl line 7"``.
    """
    if not isinstance(record, Mapping):
        raise ResultsFileError(f"{where}: expected a JSON object, got {type(record).__name__}")
    missing = [name for name in RESULT_FIELDS if name not in record]
    if missing:
        raise ResultsFileError(f"{where}: missing field(s) {', '.join(missing)}")
    for name in _STRINGS:
        if not isinstance(record[name], str) or not record[name]:
            raise ResultsFileError(f"{where}: field {name} must be a non-empty string, got {record[name]!r}")
    known = {name: record[name] for name in record if not (name in NULLABLE and record[name] is None)}
    for name in _INTS:
        if name in known and (not isinstance(known[name], int) or isinstance(known[name], bool)):
            raise ResultsFileError(f"{where}: field {name} must be an integer (or null), got {known[name]!r}")
    for name in ("steps", "decisions"):
        if name in known and known[name] < 0:
            raise ResultsFileError(f"{where}: field {name} must be >= 0, got {known[name]}")
    success = record["success"]
    if not (isinstance(success, bool) or (_is_number(success) and success in (0, 1))):
        raise ResultsFileError(f"{where}: field success must be 0 or 1 (or a bool), got {success!r}")
    for name in _UNIT_INTERVAL:
        value = known.get(name, 0.0)
        if not _is_number(value) or not (0.0 <= value <= 1.0):
            raise ResultsFileError(f"{where}: field {name} must be a number in [0, 1] (or null), got {value!r}")
    for name in _NON_NEGATIVE:
        value = known.get(name, 0.0)
        if not _is_number(value) or not math.isfinite(value) or value < 0:
            raise ResultsFileError(f"{where}: field {name} must be a finite number >= 0 (or null), got {value!r}")


def _plain(value: Any) -> Any:
    """JSON fallback for numpy scalars and arrays, which workers commonly return."""
    if hasattr(value, "item") and getattr(value, "shape", None) == ():
        return value.item()
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def encode_record(record: Mapping[str, Any]) -> tuple[dict[str, Any], bytes]:
    """The record as plain JSON types, and its line; numpy scalars become Python numbers."""
    try:
        text = json.dumps(record, sort_keys=True, allow_nan=False, separators=(",", ":"), default=_plain)
    except (TypeError, ValueError) as err:
        episode_id = record.get("episode_id") if isinstance(record, Mapping) else None
        raise ResultsFileError(f"record for episode {episode_id!r} is not plain JSON: {err}") from err
    return json.loads(text), (text + "\n").encode("utf-8")


def _cut_torn_tail(fd: int, path: Path) -> None:
    """Truncate a partial last line so the next line starts on its own."""
    size = os.fstat(fd).st_size
    if size == 0 or os.pread(fd, 1, size - 1) == b"\n":
        return
    keep, end, block = 0, size, 4096
    while end > 0:
        start = max(0, end - block)
        newline = os.pread(fd, end - start, start).rfind(b"\n")
        if newline >= 0:
            keep = start + newline + 1
            break
        end = start
    warnings.warn(
        f"{path}: dropped a partial last line of {size - keep} bytes (left by a killed run)",
        TornLineWarning,
        stacklevel=3,
    )
    os.ftruncate(fd, keep)


def append_result(path: str | os.PathLike[str], record: Mapping[str, Any]) -> None:
    """Append one validated record as a whole line, then flush and fsync.

    One `write` of the full line on an O_APPEND descriptor, so a kill leaves either the whole
    line or a torn tail that the reader drops; fsync so a line that was reported done survives a
    crash of the machine. Only one process may write a results file (the runner's parent).
    """
    path = Path(path)
    plain, data = encode_record(record)
    validate_record(plain, where=f"record for {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        _cut_torn_tail(fd, path)
        view = memoryview(data)
        while view:
            written = os.write(fd, view)
            view = view[written:]
        os.fsync(fd)
    finally:
        os.close(fd)


def read_results(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Every whole, valid line of a results file, in file order.

    A partial last line is dropped with a `TornLineWarning`. A malformed line elsewhere, a
    missing or mistyped field, or an episode_id seen twice raises `ResultsFileError` naming the
    file and line number.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"results file {path} does not exist")
    raw = path.read_bytes()
    lines = raw.split(b"\n")
    tail = lines.pop()  # bytes after the last newline: empty unless the last write was torn
    if tail:
        warnings.warn(
            f"{path}: dropped a partial last line of {len(tail)} bytes (left by a killed run)",
            TornLineWarning,
            stacklevel=2,
        )
    records: list[dict[str, Any]] = []
    first_line_of: dict[tuple[str, str], int] = {}  # an episode is one split's: files may pool splits
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        where = f"{path} line {number}"
        try:
            record = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ResultsFileError(f"{where}: not valid JSON ({err})") from err
        validate_record(record, where=where)
        episode_id = record["episode_id"]
        key = (record["split"], episode_id)
        if key in first_line_of:
            raise ResultsFileError(
                f"{where}: episode_id {episode_id!r} already appears on line {first_line_of[key]}"
                f" (split {key[0]!r}); a results file holds each episode of a split once"
            )
        first_line_of[key] = number
        records.append(record)
    return records


def completed_ids(path: str | os.PathLike[str]) -> set[str]:
    """The episode ids a results file already holds; empty when the file does not exist yet."""
    if not Path(path).exists():
        return set()
    return {record["episode_id"] for record in read_results(path)}


def select(
    records: Iterable[Mapping[str, Any]], split: str | None = None, agent: str | None = None
) -> list[dict[str, Any]]:
    """The records of one split and/or agent (None keeps all)."""
    return [
        dict(record)
        for record in records
        if (split is None or record["split"] == split) and (agent is None or record["agent"] == agent)
    ]
