"""Writing files so that a kill at any moment leaves each one whole or absent, and sharded
directories that grow episode by episode and resume after a kill.

`write_durable` is the one way the project replaces a file: a temporary sibling, fsync, rename.
`ShardWriter` is the one durable shard writer behind the decision lists (`teacher.decision_lists`)
and the SFT samples (`teacher.sft_samples`): records are buffered per episode; ended episodes are
written as one shard (its files durable, their checksums in the manifest) and only then listed in
the manifest, itself replaced durably. A shard file the manifest does not list was cut by a kill:
the writer deletes it on opening, and its episodes count as not done. The format-specific part
(how records become the shard's files) is a subclass's `write_shard`.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any, Generic, TypeVar

MANIFEST = "manifest.json"

R = TypeVar("R")


def write_durable(path: Path, data: bytes | Callable[[IO[bytes]], Any]) -> None:
    """Write `data` (bytes, or a function that writes to the open file) via a temporary file,
    fsync and rename, so `path` is either whole or absent."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        if isinstance(data, bytes):
            fh.write(data)
        else:
            data(fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def write_json(path: Path, data: Any) -> None:
    """JSON (indented, keys sorted), written durably."""
    write_durable(path, json.dumps(data, indent=1, sort_keys=True).encode())


def read_json(path: Path) -> Any:
    """JSON from `path`; a missing or malformed file is a one-line error naming it."""
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path} is missing") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None


def check_json(name: str, value: Any) -> None:
    """`value` can be written as JSON (ValueError naming `name` otherwise)."""
    try:
        json.dumps(value)
    except TypeError as err:
        raise ValueError(f"{name} must be JSON-serialisable: {err}") from None


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def directory_digest(root: str | os.PathLike[str]) -> str:
    """sha256 over every file under `root` (links followed): relative path, then content digest.
    Of content, not of place or time: a copy elsewhere has the same digest."""
    root = Path(root)
    digest = hashlib.sha256()
    seen: set[str] = set()
    for folder, dirs, files in os.walk(root, followlinks=True):
        real = os.path.realpath(folder)
        if real in seen:  # a link loop: each real directory once
            dirs[:] = []
            continue
        seen.add(real)
        dirs.sort()
        for name in sorted(files):
            path = Path(folder) / name
            digest.update(f"{path.relative_to(root).as_posix()}\0{sha256_file(path)}\n".encode())
    return digest.hexdigest()[:16]


class ShardWriter(Generic[R]):
    """Appends records episode by episode into shards listed in a manifest; reopening resumes.

    A subclass names what it stores (`records_key`: the manifest's per-shard count, e.g.
    ``n_decisions``), checks each record (`check`) and writes one shard's files (`write_shard`,
    returning {kind: path} of the files it wrote). `manifest` is the loaded or new manifest.
    """

    records_key = "n_records"
    record_word = "records"

    def __init__(self, directory: str | Path, manifest: dict[str, Any] | None, new_manifest: dict[str, Any],
                 episodes_per_shard: int = 8) -> None:  # fmt: skip
        if episodes_per_shard <= 0:
            raise ValueError(f"episodes_per_shard must be positive, got {episodes_per_shard}")
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.episodes_per_shard = episodes_per_shard
        self.discarded: list[str] = []
        if manifest is None:
            self._manifest = new_manifest
            self._write_manifest()
        else:
            self._manifest = manifest
        self._discard_strays()
        self._done = {e for shard in self._manifest["shards"] for e in shard["episodes"]}
        self._open: dict[str, list[R]] = {}
        self._ended: list[str] = []
        self._pending: list[R] = []

    # -- what a format supplies ------------------------------------------------------------

    def check(self, record: R) -> None:
        """Raise ValueError if `record` cannot join this directory."""

    def write_shard(self, name: str, records: list[R]) -> dict[str, Path]:
        raise NotImplementedError

    def manifest_text(self) -> bytes:
        return json.dumps(self._manifest, indent=1).encode()

    # -- the shared mechanics --------------------------------------------------------------

    def _discard_strays(self) -> None:
        listed = {shard["name"] for shard in self._manifest["shards"]}
        for path in sorted(self.directory.glob("shard-*")):
            if path.name.split(".")[0] not in listed or path.name.endswith(".tmp"):
                self.discarded.append(path.name)
                path.unlink()
        for path in self.directory.glob(MANIFEST + ".tmp"):
            path.unlink()
        if self.discarded:
            warnings.warn(f"{self.directory}: discarded unlisted (cut) shard files {self.discarded}", stacklevel=4)

    def _write_manifest(self) -> None:
        write_durable(self.directory / MANIFEST, self.manifest_text())

    @property
    def completed_episodes(self) -> set[str]:
        """Episodes safely on disk (what a resumed collection may skip)."""
        return set(self._done)

    def is_complete(self, episode_id: str) -> bool:
        """On disk, or ended by this writer and waiting for its shard."""
        return episode_id in self._done or episode_id in self._ended

    def add_record(self, episode_id: str, record: R) -> None:
        if self.is_complete(episode_id):
            raise ValueError(f"episode {episode_id!r} is already complete; it cannot take more {self.record_word}")
        self.check(record)
        self._open.setdefault(episode_id, []).append(record)

    def end_episode(self, episode_id: str) -> None:
        """Mark an episode complete (it may have no records); shards are cut between episodes."""
        if self.is_complete(episode_id):
            raise ValueError(f"episode {episode_id!r} was already ended")
        self._pending.extend(self._open.pop(episode_id, []))
        self._ended.append(episode_id)
        if len(self._ended) >= self.episodes_per_shard:
            self.flush()

    def flush(self) -> None:
        """Write the ended episodes as one shard and list it in the manifest."""
        if not self._ended:
            return
        name = f"shard-{len(self._manifest['shards']):06d}"
        files = self.write_shard(name, self._pending)
        self._manifest["shards"].append(
            {"name": name, self.records_key: len(self._pending), "episodes": list(self._ended),
             "sha256": {kind: sha256_file(path) for kind, path in files.items()}}
        )  # fmt: skip
        self._write_manifest()
        self._done.update(self._ended)
        self._ended, self._pending = [], []

    def close(self) -> None:
        """Flush ended episodes; records of episodes never ended are dropped (they will be redone)."""
        self.flush()
        if self._open:
            warnings.warn(f"dropping {self.record_word} of unfinished episodes {sorted(self._open)}", stacklevel=2)
            self._open.clear()

    def __enter__(self) -> ShardWriter[R]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def check_shard_files(directory: Path, shard: dict[str, Any], kinds: dict[str, str], error: type[Exception]) -> None:
    """Every file of a listed shard exists and matches its manifest checksum; `kinds` maps a
    checksum key to the file's suffix (``{"npz": ".npz", "json": ".json"}``)."""
    for kind, suffix in kinds.items():
        path = directory / f"{shard['name']}{suffix}"
        if not path.is_file():
            raise error(f"{path}: listed in the manifest but missing")
        if sha256_file(path) != shard["sha256"].get(kind):
            raise error(f"{path}: checksum differs from the manifest (file damaged or edited)")


def read_manifest(
    directory: Path,
    *,
    format_name: str,
    format_version: int,
    keys: tuple[str, ...],
    shard_keys: tuple[str, ...],
    error: type[Exception],
    what: str,
) -> dict[str, Any]:
    """A sharded directory's manifest, checked for its format, version and keys; any problem is
    an `error` naming the file and key. `what` names the directory kind ("a decision-list directory")."""
    path = directory / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise error(f"{path}: no manifest; {directory} is not {what}") from None
    except json.JSONDecodeError as err:
        raise error(f"{path}: not valid JSON ({err})") from None
    if not isinstance(manifest, dict):
        raise error(f"{path}: expected a JSON object at the top level")
    for key in ("format", "format_version", *keys, "shards"):
        if key not in manifest:
            raise error(f"{path}: missing key {key!r}")
    if manifest["format"] != format_name:
        raise error(f"{path}: format is {manifest['format']!r}, expected {format_name!r}")
    if manifest["format_version"] != format_version:
        raise error(
            f"{path}: format_version {manifest['format_version']!r} is not supported (this code reads {format_version})"
        )
    for i, shard in enumerate(manifest["shards"]):
        for key in shard_keys:
            if key not in shard:
                raise error(f"{path}: shards[{i}] is missing key {key!r}")
    return manifest
