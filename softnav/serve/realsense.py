"""`softnav client realsense`: a RealSense D435i (or a recording) in front of `softnav serve`.

Replay (`--replay DIR`, tested): sends a recording's events (`softnav.serve.recording`) in order
and prints every command the server answers. A recording made by `softnav client sim --record`
holds the arrival reports its follower made; one with none (a camera recording) reports arrival
when the recorded pose comes within the drive's radius of its waypoint, or gives up after its
`max_steps` frames, as a robot's waypoint monitor would.

Live (`pyrealsense2`, the `realsense` extra): UNTESTED HARDWARE. Colour and depth are aligned to
colour by the SDK; the pose comes from the robot's odometry (a D435i has none), read as JSON
lines `{"timestamp": s, "camera_to_world": [16 numbers]}` from `--poses` (a file or FIFO the
robot's odometry bridge writes). Commands are printed as JSON lines for the robot's controller.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from softnav.serve.client import ServeClient
from softnav.serve.recording import RecordedFrame, Recording
from softnav.serve.schema import Command, Intrinsics, Reply


def replay(
    client: ServeClient, recording: Recording, emit: Callable[[Command], None] = lambda c: None
) -> tuple[list[str], list[str], dict[str, int] | None]:
    """Send a recording through the server; returns the commands recorded, those answered now,
    and the episode's counters if it finished."""
    opened = client.open(recording.instruction, recording.intrinsics, recording.episode_id)
    sid = opened.session_id
    recorded: list[str] = []
    answered: list[str] = []
    reply: Reply | None = None
    has_arrivals = any(kind == "arrival" for kind, _ in recording.events())
    drive_frames = 0
    try:
        for kind, value in recording.events():
            if kind == "command":
                recorded.append(str(value))
                continue
            if kind == "arrival":
                reply = client.arrive(sid, bool(value))
            else:
                assert isinstance(value, RecordedFrame)
                reply = _send(client, sid, value)
            answered.append(reply.command.kind)
            emit(reply.command)
            if reply.command.kind == "done":
                continue  # only the recorded answer to this event follows
            if not has_arrivals and reply.command.kind == "drive" and kind == "frame":
                drive_frames += 1
                if _arrived(reply.command, value, drive_frames):  # type: ignore[arg-type]
                    reply = client.arrive(sid, _within(reply.command, value))  # type: ignore[arg-type]
                    answered.append(reply.command.kind)
                    emit(reply.command)
                    drive_frames = 0
        return recorded, answered, reply.counters if reply is not None else None
    finally:
        client.close(sid)


def _send(client: ServeClient, sid: str, frame: RecordedFrame) -> Reply:
    return client.send(
        sid, frame.camera_to_world, frame.step, frame.episode_over, frame.rgb, frame.depth, None, frame.timestamp
    )


def _within(command: Command, frame: RecordedFrame) -> bool:
    assert command.waypoint is not None and command.radius is not None
    base = np.asarray(frame.camera_to_world)[:3, 3]
    return bool(math.dist((base[0], base[2]), (command.waypoint[0], command.waypoint[2])) <= command.radius)


def _arrived(command: Command, frame: RecordedFrame, frames: int) -> bool:
    return _within(command, frame) or frames >= int(command.max_steps or 0)


def live_frames(
    poses: Path, width: int = 640, height: int = 480, fps: int = 15
) -> Iterator[tuple[Intrinsics, RecordedFrame]]:
    """Aligned colour + depth from a D435i with the odometry's latest pose. UNTESTED HARDWARE."""
    try:
        import pyrealsense2 as rs  # type: ignore[import-not-found]
    except ImportError:
        raise RuntimeError("the live camera needs pyrealsense2: pip install 'softnav[realsense]'") from None
    pipeline, config = rs.pipeline(), rs.config()
    config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
    config.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
    profile = pipeline.start(config)
    scale = profile.get_device().first_depth_sensor().get_depth_scale()
    align = rs.align(rs.stream.color)
    intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
    intrinsics = Intrinsics(width=intr.width, height=intr.height, fx=intr.fx, fy=intr.fy, cx=intr.ppx, cy=intr.ppy)
    pose_file = poses.open()
    pose: dict[str, Any] | None = None
    step = 0
    try:
        while True:
            frames = align.process(pipeline.wait_for_frames())
            for line in iter(pose_file.readline, ""):
                pose = json.loads(line)
            if pose is None:
                continue
            colour = np.asanyarray(frames.get_color_frame().get_data()).copy()
            depth = np.asanyarray(frames.get_depth_frame().get_data()).astype(np.float32) * scale
            matrix = np.asarray(pose["camera_to_world"], np.float64).reshape(4, 4)
            yield intrinsics, RecordedFrame(colour, depth, matrix, time.time(), step, False)
            step += 1
    finally:
        pipeline.stop()
        pose_file.close()


def run_live(client: ServeClient, instruction: str, poses: Path, emit: Callable[[Command], None]) -> None:
    """Stream the camera to the server until the episode is done. UNTESTED HARDWARE."""
    frames = live_frames(poses)
    intrinsics, first = next(frames)
    sid = client.open(instruction, intrinsics).session_id
    try:
        reply = _send(client, sid, first)
        emit(reply.command)
        drive_frames = 0
        for _, frame in frames:
            if reply.command.kind == "done":
                return
            reply = _send(client, sid, frame)
            emit(reply.command)
            if reply.command.kind == "drive":
                drive_frames += 1
                if _arrived(reply.command, frame, drive_frames):
                    reply = client.arrive(sid, _within(reply.command, frame))
                    emit(reply.command)
                    drive_frames = 0
    finally:
        client.close(sid)
