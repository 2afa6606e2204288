"""A robot's side of `softnav serve`: an HTTP client, and the simulator standing in for a robot.

`ServeClient` speaks the schema of `softnav.serve.schema`. `run_sim_client` is `softnav client
sim`: for each episode the embedded simulator renders what a robot's camera would, the client
sends it (RGB, depth in metres, camera-to-world pose, timestamp), executes the server's commands
with the simulator's shortest-path follower (`protocol.follow`, the simulator's waypoint
controller) and writes the usual result lines.
"""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from softnav.config import Config
from softnav.errors import SoftNavError
from softnav.policy.protocol import Drive, Observed, follow, observed, result_record
from softnav.serve.recording import RecordedFrame, Recorder
from softnav.serve.schema import Command, FrameHeader, Intrinsics, Opened, Reply, ServerRun, encode_frame
from softnav.types import FRONTIER, OBJECT, STOP, TURN_LEFT, Decision, EpisodeSpec


class ServeClientError(RuntimeError):
    """The server refused a request; `status` and `field` say why."""

    def __init__(self, status: int, field: str | None, message: str) -> None:
        super().__init__(f"server answered {status}: {message}")
        self.status, self.field = status, field


class ServerRunError(SoftNavError, ValueError):
    """The server decides with other settings or another seed than this client runs its episodes
    with, so their lines would be no one run's."""


class ServeClient:
    """One robot's connection to a server (sessions are opened and closed through it)."""

    def __init__(self, url: str, token: str, timeout: float = 60.0, transport: Any = None) -> None:
        import httpx

        headers = {"authorization": f"Bearer {token}"}
        if transport is not None:  # an in-process app (tests): a starlette TestClient
            self.http = transport
            self.http.headers.update(headers)
        else:
            self.http = httpx.Client(base_url=url.rstrip("/"), headers=headers, timeout=timeout)
        self._clock = 0.0
        self.requests = 0  # answered requests, for throughput figures

    def _check(self, response: Any) -> dict[str, Any]:
        self.requests += 1
        if response.status_code != 200:
            try:
                body = response.json()
            except (ValueError, json.JSONDecodeError):
                body = {"error": response.text[:200], "field": None}
            raise ServeClientError(response.status_code, body.get("field"), body.get("error", ""))
        return response.json()  # type: ignore[no-any-return]

    def next_timestamp(self) -> float:
        """Wall-clock seconds, strictly after the last frame this client sent."""
        return max(time.time(), self._clock + 1e-6)

    def health(self) -> dict[str, Any]:
        return self._check(self.http.get("/v1/health"))

    def run(self) -> ServerRun:
        """What the server decides with: agent, seed, checkpoint digest and settings."""
        return ServerRun.model_validate(self._check(self.http.get("/v1/run")))

    def open(self, instruction: str, intrinsics: Intrinsics, episode_id: str | None = None) -> Opened:
        body = {"instruction": instruction, "intrinsics": intrinsics.model_dump(), "episode_id": episode_id}
        return Opened.model_validate(self._check(self.http.post("/v1/sessions", json=body)))

    def send(
        self, session_id: str, camera_to_world: np.ndarray, step: int, episode_over: bool = False,
        rgb: np.ndarray | None = None, depth: np.ndarray | None = None, ids: np.ndarray | None = None,
        timestamp: float | None = None,
    ) -> Reply:  # fmt: skip
        """One frame (or a pose alone, when `rgb` is None)."""
        timestamp = self.next_timestamp() if timestamp is None else timestamp
        self._clock = timestamp
        image = rgb is not None
        header = FrameHeader(
            timestamp=timestamp, step=step, camera_to_world=[float(v) for v in np.asarray(camera_to_world).reshape(-1)],
            episode_over=episode_over, image=image, width=rgb.shape[1] if image else 0,
            height=rgb.shape[0] if image else 0, instance_ids=image and ids is not None,
        )  # fmt: skip
        body = encode_frame(header, rgb, depth, ids)
        response = self.http.post(
            f"/v1/sessions/{session_id}/frames", content=body, headers={"content-type": "application/octet-stream"}
        )
        return Reply.model_validate(self._check(response))

    def arrive(self, session_id: str, reached: bool) -> Reply:
        response = self.http.post(f"/v1/sessions/{session_id}/arrival", json={"reached": bool(reached)})
        return Reply.model_validate(self._check(response))

    def close(self, session_id: str) -> Reply:
        return Reply.model_validate(self._check(self.http.delete(f"/v1/sessions/{session_id}")))


def intrinsics_of(env: Any) -> Intrinsics:
    """The simulator camera's intrinsics as a robot states them (centred square-pixel pinhole)."""
    i = env.intrinsics
    return Intrinsics(width=i.width, height=i.height, fx=i.focal, fy=i.focal, cx=i.width / 2.0, cy=i.height / 2.0)


def drive_of(command: Command) -> Drive:
    """The loop's `Drive` from its wire form (what a robot's waypoint controller receives)."""
    assert command.waypoint is not None and command.radius is not None and command.max_steps is not None
    kind = OBJECT if command.target == "object" else FRONTIER
    decision = Decision(
        np.asarray(command.waypoint, np.float64),
        kind,
        -1 if command.entity_id is None else int(command.entity_id),
        command.stop_at_target,
    )
    return Drive(decision, float(command.radius), int(command.max_steps), command.render)


def run_episode(
    client: ServeClient, env: Any, episode: EpisodeSpec, send_ids: bool, latencies: list[float] | None = None,
    record: Path | None = None,
) -> tuple[Opened, dict[str, int]]:  # fmt: skip
    """One episode through the server; returns the session's agent and the loop's counters.

    `latencies` collects the seconds of every request answered with a new decision; `record`
    writes what was sent to a recording directory (`softnav.serve.recording`)."""
    obs = env.reset(episode, observe=True)
    intrinsics = intrinsics_of(env)
    opened = client.open(episode.object_category, intrinsics, episode.episode_id)
    sid = opened.session_id
    recorder = Recorder(record, episode.object_category, intrinsics, episode.episode_id) if record else None
    previous: list[Command | None] = [None]

    def send(event: Observed) -> Reply:
        started = time.perf_counter()
        frame = event.frame
        timestamp = client.next_timestamp()
        rgb, depth = (frame.rgb, frame.depth) if frame is not None else (None, None)
        ids = frame.semantic if frame is not None and send_ids else None
        reply = client.send(sid, event.camera_to_world, event.steps, event.episode_over, rgb, depth, ids, timestamp)
        if latencies is not None and reply.command.kind == "drive" and reply.command != previous[0]:
            latencies.append(time.perf_counter() - started)  # a request that carried a decision
        previous[0] = reply.command
        if recorder is not None:
            recorder.frame(RecordedFrame(rgb, depth, event.camera_to_world, timestamp, event.steps, event.episode_over))
            recorder.command(reply.command.kind)
        return reply

    try:
        reply = send(observed(obs, env))
        while reply.command.kind != "done":
            command = reply.command
            if command.kind in ("turn_left", "stop"):
                action = TURN_LEFT if command.kind == "turn_left" else STOP
                reply = send(observed(env.step(action, observe=command.render), env))
                continue
            steps = follow(env, drive_of(command))
            try:
                while True:
                    send(next(steps))  # the server answers each step with the same drive
            except StopIteration as done:
                reply = client.arrive(sid, bool(done.value))
                previous[0] = reply.command
                if recorder is not None:
                    recorder.arrival(bool(done.value))
                    recorder.command(reply.command.kind)
        assert reply.counters is not None
        return opened, reply.counters
    finally:
        if recorder is not None:
            recorder.close()
        with contextlib.suppress(ServeClientError):
            client.close(sid)


def client_identity(run: ServerRun, cfg: Config, split: str, data_dir: Path) -> dict[str, Any]:
    """The run identity of `softnav client sim` against a server: the header `softnav eval` would
    write for the same agent, checkpoint, config, split and seed. A `ServerRunError` naming the
    first settings that differ when the server decides with other settings or another seed."""
    from softnav.evaluate.identity import benchmark_digest, config_digest
    from softnav.serve.sessions import served_settings

    if run.seed != cfg.seed:
        raise ServerRunError(
            f"the server decides with seed {run.seed}, this client runs seed {cfg.seed}; pass --seed {run.seed}"
        )
    mine = served_settings(cfg)
    differ = sorted(name for name in set(mine) | set(run.settings) if mine.get(name) != run.settings.get(name))
    if differ:
        shown = "; ".join(f"{k} is {run.settings.get(k)!r} there but {mine.get(k)!r} here" for k in differ[:3])
        more = f" (and {len(differ) - 3} more)" if len(differ) > 3 else ""
        raise ServerRunError(
            f"the server decides with other settings than this client: {shown}{more}; give the client the server's"
            " --preset and --set"
        )
    return {
        "agent": run.agent,
        "split": split,
        "seed": cfg.seed,
        "checkpoint": run.checkpoint,
        "benchmark": benchmark_digest(data_dir, split),
        "config": config_digest(cfg),
    }


def run_sim_client(
    client: ServeClient, env: Any, episodes: list[EpisodeSpec], out: Path, cfg: Config, split: str, data_dir: Path,
    send_ids: bool, latencies: list[float] | None = None, record_dir: Path | None = None,
    about: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:  # fmt: skip
    """`softnav client sim`: the episodes of `split` through the server, one result line each,
    into a results file with the header `softnav eval` writes for the same run (resumable:
    episodes already in `out` are skipped; a file of another run, or without a header, is
    refused). `record_dir` keeps a recording of each episode; `about` goes into the header."""
    from softnav.evaluate.results import ResultsWriter, read_results

    identity = client_identity(client.run(), cfg, split, data_dir)
    with ResultsWriter.open(out, identity, about) as writer:
        for episode in episodes:
            if episode.episode_id in writer.done_ids:
                continue
            record = record_dir / episode.episode_id if record_dir is not None else None
            opened, counters = run_episode(client, env, episode, send_ids, latencies, record)
            line = result_record(
                episode, opened.agent, cfg.seed, env.get_metrics(), counters, steps=env.steps,
                stop_called=env.stop_called,
            )  # fmt: skip
            line.extra.update(opened.extra)
            writer.append(line.to_json_dict())
    wanted = {e.episode_id for e in episodes}
    return [r for r in read_results(out) if r["episode_id"] in wanted]
