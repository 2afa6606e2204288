"""The wire format of `softnav serve`, version 1: pydantic models and the binary frame codec.

A frame travels as one `application/octet-stream` body: a 4-byte little-endian length N, N bytes
of JSON (`FrameHeader`), then the images row-major with no padding: RGB uint8 (H, W, 3), depth
float32 little-endian (H, W) in metres (0 = no return), and, only from the simulator stand-in,
instance ids int32 (H, W). Numbers never travel as JSON arrays of pixels.
"""

from __future__ import annotations

import json
import math
import struct
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

SCHEMA_VERSION = 1


class WireError(ValueError):
    """A request that does not follow the schema; `field` names what was wrong."""

    def __init__(self, field: str, message: str, status: int = 422) -> None:
        super().__init__(message)
        self.field = field
        self.status = status


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Intrinsics(_Model):
    """A pinhole camera with the depth aligned to the colour image (pixels)."""

    width: int = Field(gt=0, le=4096)
    height: int = Field(gt=0, le=4096)
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float


class OpenSession(_Model):
    schema_version: Literal[1] = SCHEMA_VERSION
    instruction: str = Field(min_length=1, max_length=200, description="the goal category, e.g. 'toilet'")
    intrinsics: Intrinsics
    episode_id: str | None = Field(default=None, max_length=200, description="seeds the agent's randomness")


class FrameHeader(_Model):
    schema_version: Literal[1] = SCHEMA_VERSION
    timestamp: float = Field(description="seconds, strictly increasing within a session")
    step: int = Field(ge=0, description="discrete moves so far in this episode")
    camera_to_world: list[float] = Field(min_length=16, max_length=16, description="row-major 4x4, OpenGL camera")
    episode_over: bool = False
    image: bool = True  # False: a pose-only update while driving (no pixels follow)
    width: int = Field(default=0, ge=0)
    height: int = Field(default=0, ge=0)
    instance_ids: bool = False  # simulator stand-in only: int32 ids follow the depth


class ArrivalReport(_Model):
    schema_version: Literal[1] = SCHEMA_VERSION
    reached: bool


class Command(_Model):
    """What the robot does next."""

    kind: Literal["turn_left", "stop", "drive", "done"]
    render: bool = True  # send the frame after this command (False: the pose alone)
    waypoint: list[float] | None = None  # world (x, y, z) of the target on the floor, for `drive`
    target: Literal["frontier", "object"] | None = None
    stop_at_target: bool = False
    radius: float | None = None  # metres: arrived within this of the waypoint
    max_steps: int | None = None  # give up (report `reached: false`) after this many moves
    entity_id: int | None = None
    decision_seconds: float | None = None  # the agent's time for this decision


class Reply(_Model):
    session_id: str
    command: Command
    counters: dict[str, int] | None = None  # when the episode is done


class Opened(_Model):
    session_id: str
    schema_version: int
    agent: str
    extra: dict[str, object]  # what evaluation writes into every result line's `extra`


class ServerRun(_Model):
    """What the server's sessions decide with: its part of a results header's run identity
    (`softnav.evaluate.identity`), so that `softnav client sim` writes the header `softnav eval`
    would and a resumed file cannot take lines of another server."""

    agent: str
    seed: int
    checkpoint: str | None  # digest of what the agent reads of its checkpoint (None: it reads none)
    settings: dict[str, object]  # the resolved settings that can change a line, as section.key


class Health(_Model):
    status: Literal["ok"]
    schema_version: int
    agent: str
    sessions: int


def parse_model(model: type[_Model], data: bytes, where: str) -> _Model:
    """The model from JSON bytes, or a WireError naming the first wrong field."""
    try:
        return model.model_validate_json(data)
    except ValidationError as err:
        first = err.errors()[0]
        loc = ".".join(str(p) for p in first["loc"]) or where
        raise WireError(f"{where}.{loc}" if loc != where else where, f"{where}.{loc}: {first['msg']}") from None


def encode_frame(
    header: FrameHeader, rgb: np.ndarray | None = None, depth: np.ndarray | None = None, ids: np.ndarray | None = None
) -> bytes:
    """The binary body of one frame (pose-only when `header.image` is False)."""
    head = header.model_dump_json().encode()
    parts = [struct.pack("<I", len(head)), head]
    if header.image:
        assert rgb is not None and depth is not None
        parts += [np.ascontiguousarray(rgb, np.uint8).tobytes(), np.ascontiguousarray(depth, "<f4").tobytes()]
        if header.instance_ids:
            assert ids is not None
            parts.append(np.ascontiguousarray(ids, "<i4").tobytes())
    return b"".join(parts)


def decode_frame(body: bytes) -> tuple[FrameHeader, np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """Header, RGB, depth and instance ids of a frame body; a WireError names what is wrong."""
    if len(body) < 4:
        raise WireError("body", f"body: {len(body)} bytes; expected a 4-byte header length first")
    (n,) = struct.unpack("<I", body[:4])
    if n == 0 or 4 + n > len(body):
        raise WireError("body", f"body: header length {n} does not fit in {len(body)} bytes")
    try:
        json.loads(body[4 : 4 + n])
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise WireError("header", "header: not valid JSON") from None
    header = parse_model(FrameHeader, body[4 : 4 + n], "header")
    assert isinstance(header, FrameHeader)
    if not all(math.isfinite(v) for v in header.camera_to_world) or not math.isfinite(header.timestamp):
        field = "header.timestamp" if not math.isfinite(header.timestamp) else "header.camera_to_world"
        raise WireError(field, f"{field}: holds NaN or inf")
    rest = memoryview(body)[4 + n :]
    if not header.image:
        if len(rest):
            raise WireError("body", f"body: {len(rest)} bytes after a pose-only header; expected none")
        return header, None, None, None
    h, w = header.height, header.width
    if h == 0 or w == 0:
        raise WireError("header.width", "header.width/height: an image frame needs both > 0")
    sizes = [h * w * 3, h * w * 4] + ([h * w * 4] if header.instance_ids else [])
    if len(rest) != sum(sizes):
        raise WireError(
            "body", f"body: {len(rest)} image bytes; expected {sum(sizes)} for {w}x{h} (truncated or oversized)"
        )
    rgb = np.frombuffer(rest[: sizes[0]], np.uint8).reshape(h, w, 3)
    depth = np.frombuffer(rest[sizes[0] : sizes[0] + sizes[1]], "<f4").reshape(h, w).astype(np.float32)
    ids = None
    if header.instance_ids:
        ids = np.frombuffer(rest[sizes[0] + sizes[1] :], "<i4").reshape(h, w).astype(np.int32)
    return header, rgb, depth, ids
