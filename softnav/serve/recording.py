"""Recordings of what a robot sent: the simulator writes them, `softnav client realsense --replay` reads them.

A recording is a directory: `session.json` (instruction, intrinsics, episode id), `events.jsonl`
(one line per event in order: a frame with its file, or an arrival report) and `frames/NNNNNN.npz`
(rgb uint8 (H, W, 3), depth float32 (H, W) metres, camera_to_world (4, 4), timestamp, step;
pose-only updates hold no images). Replaying one sends the same requests in the same order.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from softnav.serve.schema import Intrinsics


@dataclass
class RecordedFrame:
    rgb: np.ndarray | None
    depth: np.ndarray | None
    camera_to_world: np.ndarray
    timestamp: float
    step: int
    episode_over: bool


class RecordingError(ValueError):
    """A recording directory that is missing a part or holds a malformed one."""


class Recorder:
    """Writes one session's events as they are sent."""

    def __init__(self, directory: Path, instruction: str, intrinsics: Intrinsics, episode_id: str | None) -> None:
        self.directory = Path(directory)
        (self.directory / "frames").mkdir(parents=True, exist_ok=True)
        meta = {"instruction": instruction, "intrinsics": intrinsics.model_dump(), "episode_id": episode_id}
        (self.directory / "session.json").write_text(json.dumps(meta, indent=2))
        self._events = (self.directory / "events.jsonl").open("w")
        self._n = 0

    def frame(self, frame: RecordedFrame) -> None:
        name = f"{self._n:06d}.npz"
        self._n += 1
        arrays = {"camera_to_world": frame.camera_to_world, "timestamp": frame.timestamp, "step": frame.step}
        if frame.rgb is not None and frame.depth is not None:
            arrays |= {"rgb": frame.rgb, "depth": frame.depth.astype(np.float32)}
        np.savez_compressed(self.directory / "frames" / name, **arrays)
        self._write({"kind": "frame", "file": name, "episode_over": frame.episode_over})

    def arrival(self, reached: bool) -> None:
        self._write({"kind": "arrival", "reached": bool(reached)})

    def command(self, kind: str) -> None:
        """The server's answer, kept so that a replay can be checked against it."""
        self._write({"kind": "command", "command": kind})

    def _write(self, line: dict) -> None:
        self._events.write(json.dumps(line) + "\n")
        self._events.flush()

    def close(self) -> None:
        self._events.close()


@dataclass
class Recording:
    directory: Path
    instruction: str
    intrinsics: Intrinsics
    episode_id: str | None

    @staticmethod
    def open(directory: Path) -> Recording:
        directory = Path(directory)
        meta_path = directory / "session.json"
        if not meta_path.is_file() or not (directory / "events.jsonl").is_file():
            raise RecordingError(f"recording {directory}: expected session.json and events.jsonl in it")
        try:
            meta = json.loads(meta_path.read_text())
            return Recording(
                directory, str(meta["instruction"]), Intrinsics(**meta["intrinsics"]), meta.get("episode_id")
            )
        except (KeyError, TypeError, ValueError) as err:
            raise RecordingError(f"recording {meta_path}: {err}") from None

    def events(self) -> Iterator[tuple[str, object]]:
        """("frame", RecordedFrame), ("arrival", bool) or ("command", str), in the order they happened."""
        for number, line in enumerate((self.directory / "events.jsonl").read_text().splitlines(), 1):
            try:
                event = json.loads(line)
                kind = event["kind"]
                if kind == "frame":
                    with np.load(self.directory / "frames" / event["file"]) as data:
                        yield (
                            kind,
                            RecordedFrame(
                                rgb=data.get("rgb"),
                                depth=data.get("depth"),
                                camera_to_world=data["camera_to_world"],
                                timestamp=float(data["timestamp"]),
                                step=int(data["step"]),
                                episode_over=bool(event.get("episode_over", False)),
                            ),
                        )
                elif kind == "arrival":
                    yield kind, bool(event["reached"])
                elif kind == "command":
                    yield kind, str(event["command"])
                else:
                    raise ValueError(f"unknown event kind {kind!r}")
            except (KeyError, ValueError, OSError) as err:
                raise RecordingError(f"recording {self.directory}/events.jsonl line {number}: {err}") from None
