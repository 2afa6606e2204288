"""Robot sessions over the one decision loop (`softnav.policy.protocol.decision_loop`).

The server loads an agent with its checkpoint once; every session gets its own copy of the
agent's per-episode state (weights, tokenizers and encoders are shared, `fork_agent`) and its own
map, object bank and memory inside its loop. A session's frames are the loop's `Observed`
events, its arrival reports the `Arrival` events, and the loop's next command is the reply.
Every step of any loop runs under one lock: the shared modules are not thread-safe, and the
decisions then come out exactly as in `softnav eval`.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import secrets
import threading
import time
from collections.abc import Generator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from softnav.config import Config
from softnav.evaluate import identity
from softnav.mapping.occupancy import validate_camera_to_world
from softnav.policy.protocol import Act, Arrival, Drive, MapState, Observed, ProtocolViolation, decision_loop
from softnav.serve.config import ServeConfig
from softnav.serve.schema import Command, FrameHeader, Intrinsics, OpenSession, ServerRun, WireError
from softnav.types import FRONTIER, STOP, TURN_LEFT, EpisodeSpec, Frame

log = logging.getLogger("softnav.serve")

# Agents that read the simulator's ground truth cannot serve a robot.
PRIVILEGED = ("oracle", "random", "teacher", "teacher-closest", "teacher-mixed")
_SHARED_ROOTS = ("torch", "transformers", "tokenizers", "sentence_transformers", "peft", "safetensors")


def fork_agent(agent: Any) -> Any:
    """A copy of `agent` with its own per-episode state that shares every model, tokenizer and
    tensor with the original (they are read-only at decision time)."""
    import torch

    memo: dict[int, Any] = {}
    seen: set[int] = set()

    def walk(obj: Any) -> None:
        if id(obj) in seen or isinstance(obj, (str, bytes, int, float, bool, type(None), np.ndarray)):
            return
        seen.add(id(obj))
        shared = isinstance(obj, (torch.nn.Module, torch.Tensor))  # the project's own modules too
        if shared or type(obj).__module__.split(".")[0] in _SHARED_ROOTS:
            memo[id(obj)] = obj
            return
        if isinstance(obj, dict):
            children = list(obj.values())
        elif isinstance(obj, (list, tuple, set, frozenset)):
            children = list(obj)
        else:
            children = list(getattr(obj, "__dict__", {}).values())
        for child in children:
            walk(child)

    walk(agent)
    return copy.deepcopy(agent, memo)


def hfov_of(intrinsics: Intrinsics, cfg: ServeConfig) -> float:
    """The horizontal field of view of a centred square-pixel pinhole (what the mapping models),
    or a WireError naming the intrinsic that does not fit it."""
    i = intrinsics
    if i.width * i.height > cfg.max_pixels:
        raise WireError("intrinsics.width", f"intrinsics: {i.width}x{i.height} exceeds {cfg.max_pixels} pixels")
    if abs(i.fx - i.fy) > cfg.aspect_tolerance * i.fx:
        raise WireError("intrinsics.fy", f"intrinsics.fy {i.fy}: expected square pixels (fx = {i.fx} within 1%)")
    for name, value, size in (("cx", i.cx, i.width), ("cy", i.cy, i.height)):
        if not math.isfinite(value) or abs(value - size / 2.0) > cfg.principal_point_tolerance * size:
            raise WireError(
                f"intrinsics.{name}",
                f"intrinsics.{name} {value}: expected the principal point near the image centre ({size / 2.0})",
            )
    hfov = 2.0 * math.atan((i.width / 2.0) / i.fx)
    if not math.isfinite(i.fx) or not 0.1 < hfov < math.radians(170.0):
        raise WireError("intrinsics.fx", f"intrinsics.fx {i.fx}: gives a field of view of {math.degrees(hfov):.1f} deg")
    return hfov


def command_of(command: Act | Drive | None) -> Command:
    """The wire form of one of the loop's commands (None: the episode is done)."""
    if command is None:
        return Command(kind="done", render=False)
    if isinstance(command, Act):
        kind = {TURN_LEFT: "turn_left", STOP: "stop"}[command.action]
        return Command(kind=kind, render=command.render)  # type: ignore[arg-type]
    d = command.decision
    return Command(
        kind="drive",
        render=command.render,
        waypoint=[float(v) for v in d.target],
        target="frontier" if d.kind == FRONTIER else "object",
        stop_at_target=d.stop_at_target,
        radius=command.radius,
        max_steps=command.max_steps,
        entity_id=int(d.entity_id),
        decision_seconds=command.timing_s,
    )


@dataclass
class Session:
    session_id: str
    request: OpenSession
    hfov: float
    agent: Any
    last_seen: float
    tokens: float
    loop: Generator[Any, Any, Any] | None = None
    state: MapState | None = None
    pending: Act | Drive | None = None
    done: bool = False
    counters: dict[str, int] = field(default_factory=dict)
    last_timestamp: float = -math.inf
    last_step: int = -1
    lock: threading.Lock = field(default_factory=threading.Lock)


class SessionManager:
    """Sessions of one server: limits, idle expiry, and the one compute lock."""

    def __init__(
        self, cfg: Config, agent_name: str, agent: Any, extra: dict[str, Any], limits: ServeConfig,
        checkpoint_digest: str | None = None,  # of what the agent reads (identity.checkpoint_digest)
    ) -> None:  # fmt: skip
        self.cfg = cfg
        self.agent_name = agent_name
        self.agent = agent
        self.extra = extra
        # the server's part of a results header's run identity (GET /v1/run)
        self.run = ServerRun(
            agent=agent_name, seed=cfg.seed, checkpoint=checkpoint_digest, settings=served_settings(cfg)
        )
        self.limits = limits
        self.sessions: dict[str, Session] = {}
        self._table = threading.Lock()
        self._compute = threading.Lock()
        self.clock = time.monotonic

    # -- lifecycle ----------------------------------------------------------------------------

    def open(self, request: OpenSession) -> Session:
        hfov = hfov_of(request.intrinsics, self.limits)
        self.sweep()
        with self._table:
            if len(self.sessions) >= self.limits.max_sessions:
                raise WireError("sessions", f"sessions: the server holds its limit of {self.limits.max_sessions}", 503)
            sid = secrets.token_hex(8)
            with self._compute:
                agent = fork_agent(self.agent)
            session = Session(sid, request, hfov, agent, self.clock(), tokens=self._burst())
            self.sessions[sid] = session
        log.info("session %s opened: find the %s", sid, request.instruction)
        return session

    def close(self, session_id: str) -> Session:
        with self._table:
            session = self.sessions.pop(session_id, None)
        if session is None:
            raise WireError("session_id", f"session_id {session_id!r}: no such session (closed or expired)", 404)
        log.info("session %s closed", session_id)
        return session

    def get(self, session_id: str) -> Session:
        self.sweep()
        with self._table:
            session = self.sessions.get(session_id)
        if session is None:
            raise WireError("session_id", f"session_id {session_id!r}: no such session (closed or expired)", 404)
        return session

    def sweep(self) -> int:
        """Drop sessions idle for longer than `idle_expiry_s`; returns how many."""
        now = self.clock()
        with self._table:
            stale = [s for s, v in self.sessions.items() if now - v.last_seen > self.limits.idle_expiry_s]
            for sid in stale:
                del self.sessions[sid]
        for sid in stale:
            log.info("session %s expired after %.0f s idle", sid, self.limits.idle_expiry_s)
        return len(stale)

    # -- events -------------------------------------------------------------------------------

    def frame(
        self, session: Session, header: FrameHeader, rgb: np.ndarray | None, depth: np.ndarray | None,
        ids: np.ndarray | None,
    ) -> Command:  # fmt: skip
        """Feed one frame (or pose-only update) to the session's loop; the next command."""
        with session.lock:
            self._admit(session)
            intr = session.request.intrinsics
            if header.timestamp <= session.last_timestamp:
                raise WireError(
                    "header.timestamp",
                    f"header.timestamp {header.timestamp}: not after the last frame's {session.last_timestamp}"
                    " (frames out of order)",
                    409,
                )
            if header.step < session.last_step:
                raise WireError(
                    "header.step", f"header.step {header.step}: before the last frame's {session.last_step}", 409
                )
            try:
                pose = validate_camera_to_world(
                    np.asarray(header.camera_to_world).reshape(4, 4), "header.camera_to_world"
                )
            except ValueError as err:
                raise WireError("header.camera_to_world", str(err)) from None
            frame = None
            if header.image:
                assert rgb is not None and depth is not None
                if (header.width, header.height) != (intr.width, intr.height):
                    raise WireError(
                        "header.width",
                        f"header.width/height {header.width}x{header.height}: the session opened with"
                        f" {intr.width}x{intr.height}",
                    )
                if not np.isfinite(depth).all() or (depth < 0).any():
                    raise WireError("depth", "depth: holds NaN, inf or negative metres; expected >= 0 (0 = no return)")
                if self.cfg.perception.segmenter == "ground-truth" and ids is None:
                    raise WireError(
                        "header.instance_ids",
                        "header.instance_ids: this server segments with perception.segmenter=ground-truth, which"
                        " needs simulator instance ids; a camera has none (serve with perception.segmenter=geometric)",
                    )
                if ids is not None and (ids < 0).any():
                    raise WireError("instance_ids", "instance_ids: negative ids; expected >= 0 (0 = background)")
                frame = Frame(
                    rgb=rgb, depth=depth, semantic=ids, camera_to_world=pose, hfov=session.hfov, step=header.step
                )
            elif session.loop is None:
                raise WireError("header.image", "header.image: the first frame of a session must carry an image")
            if frame is not None and session.state is not None:
                try:
                    session.state.occupancy.check_camera(pose)
                except ValueError as err:
                    raise WireError(
                        "header.camera_to_world", str(err).replace("frame.camera_to_world", "header.camera_to_world")
                    ) from None
            event = Observed(pose, header.step, header.episode_over, frame)
            if session.loop is None:
                command = self._start(session, event)
            else:
                if not isinstance(session.pending, (Act, Drive)):
                    raise WireError("session_id", "session: the episode is done; open a new session", 409)
                command = self._send(session, event)
            session.last_timestamp, session.last_step = header.timestamp, header.step
            return command

    def arrival(self, session: Session, reached: bool) -> Command:
        with session.lock:
            self._admit(session)
            if not isinstance(session.pending, Drive):
                expected = "nothing (the episode is done)" if session.done else "a frame"
                raise WireError("reached", f"arrival: no drive is under way; the session waits for {expected}", 409)
            return self._send(session, Arrival(bool(reached)))

    # -- internals ----------------------------------------------------------------------------

    def _burst(self) -> float:
        return max(1.0, self.limits.max_frame_rate_hz)

    def _admit(self, session: Session) -> None:
        """Touch the session and take one token of its rate budget (or refuse with 429)."""
        now = self.clock()
        rate = self.limits.max_frame_rate_hz
        session.tokens = min(self._burst(), session.tokens + (now - session.last_seen) * rate)
        session.last_seen = now
        if session.tokens < 1.0:
            raise WireError("rate", f"rate: more than {rate:g} requests per second in this session", 429)
        session.tokens -= 1.0

    def _start(self, session: Session, first: Observed) -> Command:
        from softnav.evaluate.runner import episode_seed, seed_everything

        request = session.request
        position = first.camera_to_world[:3, 3] - np.array([0.0, self.cfg.sim.camera_height, 0.0])
        episode = EpisodeSpec(
            episode_id=request.episode_id or session.session_id,
            scene_id="",
            split="",
            start_position=tuple(float(v) for v in position),  # type: ignore[arg-type]
            start_rotation=(0.0, 0.0, 0.0, 1.0),
            object_category=request.instruction,
            geodesic_distance=0.0,
            goals=[],
        )
        cfg = self.cfg
        session.state = MapState(cfg.mapping, position, float(position[1]), cfg.perception)
        with self._compute:
            seed_everything(episode_seed(episode.episode_id, cfg.seed))  # as `softnav eval` seeds an episode
            session.loop = decision_loop(
                session.agent, episode, first, cfg.protocol, cfg.mapping, cfg.sim.camera_height, cfg.perception,
                state=session.state,
            )  # fmt: skip
            return self._advance(session, lambda: next(session.loop))  # type: ignore[arg-type]

    def _send(self, session: Session, event: Observed | Arrival) -> Command:
        assert session.loop is not None
        with self._compute:
            return self._advance(session, lambda: session.loop.send(event))  # type: ignore[union-attr]

    def _advance(self, session: Session, step: Any) -> Command:
        try:
            session.pending = step()
        except StopIteration as stop:
            session.pending, session.done = None, True
            counters, _ = stop.value
            session.counters = {k: int(v) for k, v in counters.items()}
        except ProtocolViolation as err:
            session.pending, session.done = None, True
            raise WireError("event", str(err), 409) from None
        except Exception as err:  # the loop is dead: say so in one line, keep serving the rest
            session.pending, session.done = None, True
            log.exception("session %s: the decision loop failed", session.session_id)
            raise WireError(
                "session_id", f"session: the decision loop failed ({type(err).__name__}: {err})", 500
            ) from None
        return command_of(session.pending)


def build_manager(cfg: Config, agent_name: str, checkpoint: str | None, limits: ServeConfig) -> SessionManager:
    """Load `agent_name` with its checkpoint once, for every session; ValueError on an agent that
    cannot serve a robot (it reads the simulator's ground truth, or picks every action itself)."""
    from softnav.evaluate.agents import build_agent, check_agent

    check_agent(agent_name, checkpoint, cfg)
    if agent_name in PRIVILEGED:
        raise ValueError(f"agent '{agent_name}' reads the simulator's ground truth or acts every step; it cannot serve")
    if agent_name in ("random-frontier", "nearest-frontier") and cfg.eval.recogniser == "ground-truth":
        raise ValueError(
            f"agent '{agent_name}' with eval.recogniser=ground-truth reads the simulator's goal; serve it with"
            " --set eval.recogniser=encoder --checkpoint DIR"
        )
    for name in ("max_sessions", "max_frame_bytes", "max_pixels"):
        if int(getattr(limits, name)) < 1:
            raise ValueError(f"serve.{name} {getattr(limits, name)!r}: expected a positive number")
    for name in ("idle_expiry_s", "max_frame_rate_hz"):
        if not float(getattr(limits, name)) > 0:
            raise ValueError(f"serve.{name} {getattr(limits, name)!r}: expected a positive number")
    built = build_agent(agent_name, None, cfg, cfg.seed, checkpoint)
    extra = dict(built.extra)
    if cfg.perception.segmenter != "ground-truth":  # as `softnav eval` writes it
        extra["segmenter"] = cfg.perception.segmenter
    digest = identity.checkpoint_digest(agent_name, checkpoint, cfg.eval.scene_encoder)
    return SessionManager(cfg, agent_name, built.agent, extra, limits, digest)


def served_settings(cfg: Config) -> dict[str, Any]:
    """The settings a server and its client must share for their lines to be one run's: those
    that can change a line, less the serve section (a server's address and limits change none),
    as JSON gives them (a tuple is a list)."""
    return json.loads(json.dumps(identity.outcome_settings(cfg, leave_out=("serve",))))
