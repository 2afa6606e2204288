"""Results files: one JSON line per episode, appended as each episode finishes (DESIGN.md §3).

The file is the only record of a run: aggregates are recomputed from it, and a resumed run
reads it to know what is done. So a line counts only once it is whole (ends in a newline): a
kill mid-write leaves a torn tail, which the reader drops with a warning and the next writer
cuts off before writing. Anything else that is wrong (a bad field, a duplicate episode) is an
error naming the file and line, because counting it would give a silently wrong aggregate.

The first line is the run's header (`{"results_header": 1, "run": {...}, "about": {...}}`):
`run` is the identity a resumed run must match (agent, split, seed, and digests of the
checkpoint, the benchmark and the resolved config), `about` is for people (preset, overrides).
It is a line of the file rather than a sidecar so that it cannot be separated from its lines by
a copy, is written under the same lock, and leaves every result line as it was. Files written
before there was a header are still read, with a `LegacyResultsWarning`, but not appended to.

`ResultsWriter` is the one way to write a file: it takes an advisory lock (one writer at a
time), refuses a file that does not parse as results (never truncating what is not ours) or
holds another run, drops only a torn last line after a valid one, and appends whole lines.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from softnav.errors import SoftNavError
from softnav.types import RESULT_FIELDS

HEADER_KEY = "results_header"
HEADER_VERSION = 1
# What a resumed run must share with the file's header; all are plain JSON values (a digest is a
# hex string, a checkpoint digest None for an agent that reads none).
IDENTITY_FIELDS = ("agent", "split", "seed", "checkpoint", "benchmark", "config")

# Expected type of each required field. Rates are numbers; counts are ints; bools are not ints here.
_STRINGS = ("episode_id", "scene_id", "split", "object_category", "agent")
_INTS = ("steps", "decisions", "seed")
_UNIT_INTERVAL = ("spl", "soft_spl")
_NON_NEGATIVE = ("distance_to_goal", "path_length", "geodesic_distance")
# Fields a line may leave null when its source did not record them (an imported run of another
# system has no soft_spl or path_length); tables show such a metric as unknown, never as 0.
# The identity of the episode and its success are always known.
NULLABLE = (*_INTS, *_UNIT_INTERVAL, *_NON_NEGATIVE)


class ResultsFileError(SoftNavError, ValueError):
    """A results file (or a record meant for one) does not hold what DESIGN.md §3 requires."""


class RunMismatchError(ResultsFileError):
    """A results file holds another run (its header's identity differs), or no header at all."""


class ResultsFileLockedError(ResultsFileError):
    """Another process holds the results file's lock: it is writing that file now."""


class TornLineWarning(UserWarning):
    """The file ended in a partial line (a run was killed mid-write); it was not counted."""


class LegacyResultsWarning(UserWarning):
    """The file has no run header (written before there was one): its run cannot be checked."""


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


@dataclass
class ResultsFile:
    """A parsed results file: its header (None for a file written before headers), its records,
    and where its whole lines end (anything after `valid_end` is a torn tail)."""

    path: Path
    header: dict[str, Any] | None
    records: list[dict[str, Any]]
    valid_end: int
    torn_bytes: int

    @property
    def identity(self) -> dict[str, Any] | None:
        return None if self.header is None else dict(self.header["run"])


def make_header(identity: Mapping[str, Any], about: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The header record of a run: `identity` must give every IDENTITY_FIELD."""
    missing = [name for name in IDENTITY_FIELDS if name not in identity]
    if missing:
        raise ResultsFileError(f"run identity lacks field(s) {', '.join(missing)}")
    run = {name: identity[name] for name in IDENTITY_FIELDS}
    return {HEADER_KEY: HEADER_VERSION, "run": run, "about": dict(about or {})}


def _is_header(record: Any) -> bool:
    return isinstance(record, Mapping) and HEADER_KEY in record


def _check_header(record: Mapping[str, Any], where: str) -> None:
    if record[HEADER_KEY] != HEADER_VERSION:
        raise ResultsFileError(
            f"{where}: results header version {record[HEADER_KEY]!r}; this softnav reads version {HEADER_VERSION}"
        )
    run = record.get("run")
    missing = [name for name in IDENTITY_FIELDS if not isinstance(run, Mapping) or name not in run]
    if missing:
        raise ResultsFileError(f"{where}: results header lacks run field(s) {', '.join(missing)}")


def parse_results(path: Path, raw: bytes) -> ResultsFile:
    """Parse the bytes of a results file; raise `ResultsFileError` naming the file and line
    unless every whole line is the header (first line only) or a valid record, each episode
    once. A file with bytes but no valid line is not a results file, torn or not."""
    lines = raw.split(b"\n")
    tail = lines.pop()  # bytes after the last newline: empty unless the last write was torn
    header: dict[str, Any] | None = None
    records: list[dict[str, Any]] = []
    first_line_of: dict[tuple[str, str], int] = {}  # an episode is one split's: files may pool splits
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        where = f"{path} line {number}"
        try:
            record = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            if header is None and not records:
                raise ResultsFileError(
                    f"{path}: not a results file (line {number} is not JSON: {err}); expected JSON lines"
                ) from err
            raise ResultsFileError(f"{where}: not valid JSON ({err})") from err
        if _is_header(record):
            if header is not None or records:
                raise ResultsFileError(f"{where}: a second results header; a results file holds one run")
            _check_header(record, where)
            header = record
            continue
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
    if raw and header is None and not records:
        shown = "no newline in it" if not lines else "no result line in it"
        raise ResultsFileError(f"{path}: not a results file ({len(raw)} bytes, {shown}); expected JSON lines")
    return ResultsFile(path, header, records, len(raw) - len(tail), len(tail))


def _torn_message(path: Path, torn_bytes: int) -> str:
    return f"{path}: dropped a partial last line of {torn_bytes} bytes (left by a killed run)"


def read_results_file(path: str | os.PathLike[str]) -> ResultsFile:
    """The header and every whole, valid line of a results file (see `parse_results`).

    A torn last line is dropped with a `TornLineWarning` naming its bytes; a file without a
    header gives a `LegacyResultsWarning`.
    """
    path = Path(path)
    if path.is_dir():
        raise ResultsFileError(f"{path}: is a directory; expected a results file (JSON lines)")
    if not path.is_file():
        raise FileNotFoundError(f"results file {path} does not exist")
    parsed = parse_results(path, path.read_bytes())
    if parsed.torn_bytes:
        warnings.warn(_torn_message(path, parsed.torn_bytes), TornLineWarning, stacklevel=2)
    if parsed.header is None and parsed.records:
        warnings.warn(
            f"{path}: no run header (written before softnav recorded one); its agent, seed and benchmark"
            " cannot be checked",
            LegacyResultsWarning,
            stacklevel=2,
        )
    return parsed


def read_results(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Every whole, valid result line of a results file, in file order (the header left out).

    A partial last line is dropped with a `TornLineWarning`. A malformed line elsewhere, a
    missing or mistyped field, or an episode_id seen twice raises `ResultsFileError` naming the
    file and line number.
    """
    return read_results_file(path).records


def read_header(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The run header of a results file, or None for a file written before headers."""
    return read_results_file(path).header


def completed_ids(path: str | os.PathLike[str]) -> set[str]:
    """The episode ids a results file already holds; empty when the file does not exist yet."""
    if not Path(path).exists():
        return set()
    return {record["episode_id"] for record in read_results(path)}


def identity_mismatch(stored: Mapping[str, Any], wanted: Mapping[str, Any]) -> list[str]:
    """The identity fields that differ, each as "field is X there but Y here"."""
    return [
        f"{name} is {stored.get(name)!r} there but {wanted.get(name)!r} here"
        for name in IDENTITY_FIELDS
        if stored.get(name) != wanted.get(name)
    ]


def _lock_holder(fd: int) -> int | None:
    """The pid holding a flock on `fd`'s file, from /proc/locks (Linux); None where unknown."""
    st = os.fstat(fd)
    exact = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    try:
        table = Path("/proc/locks").read_text()
    except OSError:
        return None
    by_inode = None
    for line in table.splitlines():
        parts = line.split()
        if len(parts) < 6 or "->" in parts or parts[1] != "FLOCK":
            continue
        if parts[5] == exact:
            return int(parts[4])
        if parts[5].rsplit(":", 1)[-1] == str(st.st_ino):  # overlay filesystems report the lower device
            by_inode = int(parts[4])
    return by_inode


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        written = os.write(fd, view)
        view = view[written:]


@dataclass
class ResultsWriter:
    """The one writer of a results file: locked, checked against the run, appending whole lines.

    `ResultsWriter.open(path, identity)` takes the file's lock (`fcntl.flock`, so a second
    writer fails at once naming the holder's pid; the kernel drops it when the process dies),
    parses what is there and refuses a file that is not results or holds another run, cuts a
    torn last line, and writes the header into a new file. Use it as a context manager (or call
    `close`); any backend that runs episodes calls `append` for each finished one.
    """

    path: Path
    identity: dict[str, Any] | None
    done_ids: set[str] = field(default_factory=set)  # this file's episode ids (one split's, for a run)
    _done_keys: set[tuple[str, str]] = field(default_factory=set)  # (split, episode_id): what a line may not repeat
    _fd: int = -1

    @classmethod
    def open(
        cls,
        path: str | os.PathLike[str],
        identity: Mapping[str, Any] | None = None,
        about: Mapping[str, Any] | None = None,
    ) -> ResultsWriter:
        """Open `path` for appending this run's lines; `identity` None skips the run check."""
        path = Path(path)
        if path.is_dir():
            raise ResultsFileError(f"{path}: is a directory; expected a results file (JSON lines)")
        header = make_header(identity, about) if identity is not None else None
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _lock_holder(fd)
                who = f"process {holder}" if holder is not None else "another process"
                raise ResultsFileLockedError(
                    f"{path}: {who} is writing this results file now; wait for it to finish or pass another --out"
                ) from None
            writer = cls(path, dict(identity) if identity is not None else None, _fd=fd)
            writer._prepare(header)
        except BaseException:
            os.close(fd)
            raise
        return writer

    def _prepare(self, header: dict[str, Any] | None) -> None:
        size = os.fstat(self._fd).st_size
        raw = os.pread(self._fd, size, 0) if size else b""
        parsed = parse_results(self.path, raw)
        if self.identity is not None:
            start_fresh = f"pass another --out, or move {self.path} aside to start a new file"
            if parsed.header is None and parsed.records:
                raise RunMismatchError(
                    f"{self.path}: no run header (written before softnav recorded one), so its {len(parsed.records)}"
                    f" line(s) cannot be checked against this run; {start_fresh}"
                )
            if parsed.header is not None:
                differ = identity_mismatch(parsed.identity or {}, self.identity)
                if differ:
                    asked = parsed.header.get("about")
                    that_run = f"; that run was asked for as {json.dumps(asked, sort_keys=True)}" if asked else ""
                    raise RunMismatchError(
                        f"{self.path} holds another run ({'; '.join(differ)}{that_run}); {start_fresh}"
                    )
        if parsed.torn_bytes:
            warnings.warn(_torn_message(self.path, parsed.torn_bytes), TornLineWarning, stacklevel=4)
            os.ftruncate(self._fd, parsed.valid_end)
        self.done_ids = {record["episode_id"] for record in parsed.records}
        self._done_keys = {(record["split"], record["episode_id"]) for record in parsed.records}
        if header is not None and parsed.header is None:
            self._write_line(encode_record(header)[1])

    def _write_line(self, data: bytes) -> None:
        """One whole line, fsynced; on failure (disk full) the file is cut back to where it was."""
        size = os.fstat(self._fd).st_size
        try:
            _write_all(self._fd, data)
            os.fsync(self._fd)
        except OSError as err:
            with contextlib.suppress(OSError):  # if even this fails, the next writer drops the torn tail
                os.ftruncate(self._fd, size)
            raise OSError(
                err.errno, f"{err.strerror}; the lines written before are kept, rerun to resume", str(self.path)
            ) from err

    def append(self, record: Mapping[str, Any]) -> None:
        """Append one validated record of this run as a whole line, then fsync.

        One `write` of the full line on an O_APPEND descriptor, so a kill leaves either the whole
        line or a torn tail that the next reader drops; fsync so a line that was reported done
        survives a crash of the machine.
        """
        if self._fd < 0:
            raise ResultsFileError(f"{self.path}: the writer is closed")
        plain, data = encode_record(record)
        validate_record(plain, where=f"record for {self.path}")
        if self.identity is not None:
            for name in ("agent", "split", "seed"):
                if plain[name] != self.identity[name]:
                    raise ResultsFileError(
                        f"record for {self.path}: {name} {plain[name]!r} is not this run's {self.identity[name]!r}"
                    )
        key = (plain["split"], plain["episode_id"])  # an imported file may pool splits whose ids repeat
        if key in self._done_keys:
            raise ResultsFileError(f"{self.path}: already holds episode {key[1]!r} of split {key[0]!r}")
        self._write_line(data)
        self.done_ids.add(key[1])
        self._done_keys.add(key)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)  # releases the lock
            self._fd = -1

    def __enter__(self) -> ResultsWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def append_result(path: str | os.PathLike[str], record: Mapping[str, Any]) -> None:
    """Append one validated record to `path` without a run check (a `ResultsWriter` for one line)."""
    plain, _ = encode_record(record)
    validate_record(plain, where=f"record for {path}")  # before the file is created
    with ResultsWriter.open(path) as writer:
        writer.append(record)


def select(
    records: Iterable[Mapping[str, Any]], split: str | None = None, agent: str | None = None
) -> list[dict[str, Any]]:
    """The records of one split and/or agent (None keeps all)."""
    return [
        dict(record)
        for record in records
        if (split is None or record["split"] == split) and (agent is None or record["agent"] == agent)
    ]
