"""`softnav serve` against bad input and faults: every refusal is one line of JSON naming the field."""

from __future__ import annotations

import dataclasses
import json
import logging
import math

import numpy as np
import pytest
from _serve_helpers import GEOMETRIC, TOKEN, config, serving, small_encoder_checkpoint
from starlette.testclient import TestClient

from softnav.evaluate.identity import benchmark_digest, checkpoint_digest, config_digest
from softnav.policy.protocol import observed
from softnav.serve.app import create_app
from softnav.serve.client import (
    ServeClient,
    ServeClientError,
    ServerRunError,
    client_identity,
    intrinsics_of,
    run_episode,
)
from softnav.serve.schema import FrameHeader, ServerRun, encode_frame
from softnav.serve.sessions import build_manager, served_settings
from softnav.sim.benchmark import load_episodes
from softnav.sim.env import NavEnv, SceneStore


class FakeClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture(scope="module")
def setup(micro_benchmark, tmp_path_factory):
    _, data_dir = micro_benchmark
    cfg = config(GEOMETRIC)
    checkpoint = str(small_encoder_checkpoint(tmp_path_factory.mktemp("run")))
    env = NavEnv(cfg.sim, SceneStore(data_dir / "homes", cfg.sim))
    episode = load_episodes(data_dir, "val_seen")[0]
    first = observed(env.reset(episode), env)
    return cfg, checkpoint, env, episode, first


@pytest.fixture
def server(setup):
    """A fresh server with a fake clock: limits of 3 sessions, 10 frames/s, 30 s idle expiry, 1 MB frames."""
    cfg, checkpoint, *_ = setup
    limits = dataclasses.replace(
        cfg.serve, max_sessions=3, max_frame_rate_hz=10.0, idle_expiry_s=30.0, max_frame_bytes=1_000_000
    )
    manager = build_manager(cfg, "3d-policy", checkpoint, limits)
    manager.clock = FakeClock()
    with TestClient(create_app(manager, TOKEN)) as http:
        http.headers.update({"authorization": f"Bearer {TOKEN}"})
        yield manager, http


def open_body(env, **changes) -> dict:
    intrinsics = intrinsics_of(env).model_dump() | changes
    return {"instruction": "bed", "intrinsics": intrinsics, "episode_id": "fault-test"}


def frame_body(first, *, timestamp=1.0, step=0, depth=None, pose=None, cut=0) -> bytes:
    frame = first.frame
    depth = frame.depth if depth is None else depth
    pose = first.camera_to_world if pose is None else pose
    header = FrameHeader(
        timestamp=timestamp, step=step, camera_to_world=[float(v) for v in np.asarray(pose).reshape(-1)],
        width=depth.shape[1], height=depth.shape[0],
    )  # fmt: skip
    body = encode_frame(header, frame.rgb, depth)
    return body[: len(body) - cut] if cut else body


def post_frame(http, sid: str, body: bytes):
    return http.post(f"/v1/sessions/{sid}/frames", content=body, headers={"content-type": "application/octet-stream"})


def assert_error(response, status: int, field: str) -> None:
    assert response.status_code == status, response.text
    assert "\n" not in response.text
    body = response.json()
    assert set(body) == {"error", "field"} and body["field"] == field, body
    assert body["error"]


def opened(http, env) -> str:
    response = http.post("/v1/sessions", json=open_body(env))
    assert response.status_code == 200, response.text
    return response.json()["session_id"]


def test_health_answers_without_a_token(server) -> None:
    _, http = server
    body = http.get("/v1/health", headers={"authorization": ""}).json()
    assert body == {"status": "ok", "schema_version": 1, "agent": "3d-policy", "sessions": 0}


def test_missing_or_wrong_token_is_401_and_never_logged(server, setup, caplog) -> None:
    _, http = server
    env = setup[2]
    caplog.set_level(logging.DEBUG)
    wrong = "wrong-token-77ad01"
    for headers in ({"authorization": ""}, {"authorization": f"Bearer {wrong}"}, {"authorization": TOKEN}):
        assert_error(http.post("/v1/sessions", json=open_body(env), headers=headers), 401, "authorization")
    sid = opened(http, env)  # with the token: logged by session id only
    assert_error(http.delete(f"/v1/sessions/{sid}", headers={"authorization": "Bearer x"}), 401, "authorization")
    logged = "\n".join(r.getMessage() for r in caplog.records)
    assert sid in logged
    assert TOKEN not in logged and wrong not in logged


def test_the_run_endpoint_needs_the_token_and_says_what_the_server_decides_with(server, setup) -> None:
    _, http = server
    cfg, checkpoint, *_ = setup
    assert_error(http.get("/v1/run", headers={"authorization": ""}), 401, "authorization")
    run = ServerRun.model_validate(http.get("/v1/run").json())
    assert run.agent == "3d-policy" and run.seed == cfg.seed
    assert run.checkpoint == checkpoint_digest("3d-policy", checkpoint) and run.checkpoint is not None
    assert run.settings == served_settings(cfg) and run.settings["perception.segmenter"] == "geometric"
    assert not any(name.startswith("serve.") for name in run.settings)  # this server's limits are not the client's


def test_a_client_with_other_settings_or_another_seed_than_the_server_is_refused(setup, micro_benchmark) -> None:
    cfg, *_ = setup
    _, data_dir = micro_benchmark
    run = ServerRun(agent="3d-policy", seed=cfg.seed, checkpoint="0" * 16, settings=served_settings(cfg))
    identity = client_identity(run, cfg, "val_seen", data_dir)
    assert identity == {
        "agent": "3d-policy", "split": "val_seen", "seed": cfg.seed, "checkpoint": "0" * 16,
        "benchmark": benchmark_digest(data_dir, "val_seen"), "config": config_digest(cfg),
    }  # fmt: skip
    other = dataclasses.replace(cfg, perception=dataclasses.replace(cfg.perception, segmenter="ground-truth"))
    with pytest.raises(
        ServerRunError, match=r"^the server .*perception.segmenter is 'geometric' there but 'ground-truth'"
    ):
        client_identity(run, other, "val_seen", data_dir)
    with pytest.raises(ServerRunError, match="seed"):
        client_identity(run, dataclasses.replace(cfg, seed=cfg.seed + 1), "val_seen", data_dir)
    address = dataclasses.replace(cfg, serve=dataclasses.replace(cfg.serve, port=1, max_sessions=1))
    assert client_identity(run, address, "val_seen", data_dir)["agent"] == "3d-policy"  # a server's limits: no matter


def test_the_access_log_of_a_real_server_holds_no_token(setup, caplog) -> None:
    cfg, checkpoint, env, *_ = setup
    caplog.set_level(logging.INFO)
    wrong = "wrong-token-0c3b2e"
    with serving(create_app(build_manager(cfg, "3d-policy", checkpoint, cfg.serve), TOKEN), access_log=True) as url:
        with pytest.raises(ServeClientError, match="401"):
            ServeClient(url, wrong).open("bed", intrinsics_of(env))
        client = ServeClient(url, TOKEN)
        client.close(client.open("bed", intrinsics_of(env)).session_id)
    logged = "\n".join(r.getMessage() for r in caplog.records)
    assert "POST /v1/sessions" in logged and "401" in logged  # the access log is on
    assert TOKEN not in logged and wrong not in logged


def test_truncated_and_oversized_frames(server, setup) -> None:
    _, http = server
    env, first = setup[2], setup[4]
    sid = opened(http, env)
    assert_error(post_frame(http, sid, frame_body(first, cut=10)), 422, "body")
    assert_error(post_frame(http, sid, frame_body(first) + b"\0" * 8), 422, "body")
    assert_error(post_frame(http, sid, b"\1\0"), 422, "body")
    assert_error(post_frame(http, sid, b"\0" * 1_000_001), 413, "body")
    assert post_frame(http, sid, frame_body(first)).json()["command"]["kind"] == "turn_left"  # still served


@pytest.mark.parametrize("bad", [math.nan, math.inf, -0.5])
def test_nan_inf_or_negative_depth(server, setup, bad) -> None:
    _, http = server
    env, first = setup[2], setup[4]
    depth = first.frame.depth.copy()
    depth[10, 10] = bad
    assert_error(post_frame(http, opened(http, env), frame_body(first, depth=depth)), 422, "depth")


def test_a_non_rigid_pose(server, setup) -> None:
    _, http = server
    env, first = setup[2], setup[4]
    sid = opened(http, env)
    sheared = first.camera_to_world.copy()
    sheared[0, 1] += 0.3
    assert_error(post_frame(http, sid, frame_body(first, pose=sheared)), 422, "header.camera_to_world")
    scaled = first.camera_to_world.copy()
    scaled[:3, :3] *= 2.0
    assert_error(post_frame(http, sid, frame_body(first, pose=scaled)), 422, "header.camera_to_world")


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"fy": 300.0}, "intrinsics.fy"),
        ({"cx": 10.0}, "intrinsics.cx"),
        ({"cy": -5.0}, "intrinsics.cy"),
        ({"fx": -1.0}, "session.intrinsics.fx"),
        ({"width": 0}, "session.intrinsics.width"),
    ],
)
def test_wrong_intrinsics(server, setup, change, field) -> None:
    _, http = server
    env = setup[2]
    assert_error(http.post("/v1/sessions", json=open_body(env, **change)), 422, field)


def test_a_frame_of_another_size_than_the_intrinsics(server, setup) -> None:
    _, http = server
    env, first = setup[2], setup[4]
    body = open_body(env, width=env.intrinsics.width * 2, cx=env.intrinsics.width, fx=env.intrinsics.focal * 2)
    body["intrinsics"]["fy"] = body["intrinsics"]["fx"]
    sid = http.post("/v1/sessions", json=body).json()["session_id"]
    assert_error(post_frame(http, sid, frame_body(first)), 422, "header.width")


def test_frames_out_of_order(server, setup) -> None:
    manager, http = server
    env, first = setup[2], setup[4]
    sid = opened(http, env)
    assert post_frame(http, sid, frame_body(first, timestamp=5.0)).status_code == 200
    manager.clock.now += 1.0
    assert_error(post_frame(http, sid, frame_body(first, timestamp=4.0, step=1)), 409, "header.timestamp")
    assert_error(http.post(f"/v1/sessions/{sid}/arrival", json={"reached": True}), 409, "reached")  # no drive yet


def test_a_vanished_client_expires_and_the_others_are_served(server, setup) -> None:
    manager, http = server
    env, first = setup[2], setup[4]
    gone, alive = opened(http, env), opened(http, env)
    assert post_frame(http, gone, frame_body(first)).status_code == 200
    for t in range(1, 5):  # the live client sends a frame every 10 s; the other never again
        manager.clock.now += 10.0
        response = post_frame(http, alive, frame_body(first, timestamp=float(t), step=0 if t == 1 else t - 1))
        assert response.status_code == 200, response.text
    assert_error(post_frame(http, gone, frame_body(first, timestamp=9.0, step=1)), 404, "session_id")
    assert http.get("/v1/health").json()["sessions"] == 1


def test_rate_and_session_limits(server, setup) -> None:
    _, http = server
    env, first = setup[2], setup[4]
    sid = opened(http, env)
    codes = [post_frame(http, sid, frame_body(first, timestamp=float(t), step=t)).status_code for t in range(1, 14)]
    assert 429 in codes  # 10 frames per second, a burst of 10, the clock stands still
    assert_error(post_frame(http, sid, frame_body(first, timestamp=99.0, step=99)), 429, "rate")
    opened(http, env), opened(http, env)
    assert_error(http.post("/v1/sessions", json=open_body(env)), 503, "sessions")


def test_ground_truth_segmentation_needs_instance_ids(setup) -> None:
    cfg, checkpoint, env, _, first = setup
    gt = dataclasses.replace(cfg, perception=dataclasses.replace(cfg.perception, segmenter="ground-truth"))
    with TestClient(create_app(build_manager(gt, "3d-policy", checkpoint, cfg.serve), TOKEN)) as http:
        http.headers.update({"authorization": f"Bearer {TOKEN}"})
        assert_error(post_frame(http, opened(http, env), frame_body(first)), 422, "header.instance_ids")


def test_privileged_agents_cannot_serve(setup) -> None:
    cfg = setup[0]
    for agent in ("oracle", "teacher"):
        with pytest.raises(ValueError, match="cannot serve"):
            build_manager(cfg, agent, None, cfg.serve)
    with pytest.raises(ValueError, match=r"eval\.recogniser=encoder"):
        build_manager(cfg, "nearest-frontier", None, cfg.serve)


def random_request(rng: np.random.Generator, sid: str, first) -> tuple[str, str, dict]:
    """One malformed request of a random kind."""
    valid = frame_body(first, timestamp=1e9)
    kind = int(rng.integers(9))
    if kind == 0:  # random bytes as a frame
        return "POST", f"/v1/sessions/{sid}/frames", {"content": rng.bytes(int(rng.integers(0, 4000)))}
    if kind == 1:  # a valid frame cut anywhere
        return "POST", f"/v1/sessions/{sid}/frames", {"content": valid[: int(rng.integers(0, len(valid) - 1))]}
    if kind == 2:  # a header of random JSON
        head = json.dumps({"timestamp": rng.choice(["x", None, 1e400, -1]), "step": int(rng.integers(-5, 5))})
        return "POST", f"/v1/sessions/{sid}/frames", {"content": len(head).to_bytes(4, "little") + head.encode()}
    if kind == 3:  # a random field of the header flipped
        data = json.loads(valid[4 : 4 + int.from_bytes(valid[:4], "little")])
        key = list(data)[int(rng.integers(len(data)))]
        data[key] = [None, "nan", -1, {"a": 1}, [1.0] * 3][int(rng.integers(5))]
        head = json.dumps(data).encode()
        return "POST", f"/v1/sessions/{sid}/frames", {"content": len(head).to_bytes(4, "little") + head}
    if kind == 4:  # a session body of random JSON
        return "POST", "/v1/sessions", {"content": json.dumps({"instruction": int(rng.integers(9)), "x": 1}).encode()}
    if kind == 5:  # an unknown session
        return "POST", f"/v1/sessions/{rng.bytes(4).hex()}/frames", {"content": valid}
    if kind == 6:  # an arrival of garbage
        return "POST", f"/v1/sessions/{sid}/arrival", {"content": rng.bytes(int(rng.integers(0, 50)))}
    if kind == 7:  # a wrong method or path
        return str(rng.choice(["GET", "PUT", "PATCH"])), f"/v1/sessions/{sid}/{rng.bytes(2).hex()}", {}
    return "POST", "/v1/sessions", {"content": b"{" * int(rng.integers(1, 30))}  # broken JSON


def test_a_thousand_malformed_requests_then_a_correct_episode(server, setup, tmp_path) -> None:
    manager, http = server
    _, _, env, episode, first = setup
    manager.limits = dataclasses.replace(manager.limits, max_frame_rate_hz=1e6)
    sid = opened(http, env)
    rng = np.random.default_rng(0)
    for _ in range(1000):
        method, path, kwargs = random_request(rng, sid, first)
        response = http.request(method, path, **kwargs)
        assert 400 <= response.status_code < 500, (method, path, response.status_code, response.text)
        body = response.json()
        assert set(body) == {"error", "field"} and "\n" not in response.text
    http.delete(f"/v1/sessions/{sid}")
    # the next valid client gets exactly what a fresh server gives
    _, counters = run_episode(ServeClient("", TOKEN, transport=http), env, episode, send_ids=False)
    cfg, checkpoint = setup[0], setup[1]
    fresh = build_manager(cfg, "3d-policy", checkpoint, dataclasses.replace(cfg.serve, max_frame_rate_hz=1e6))
    with TestClient(create_app(fresh, TOKEN)) as clean:
        _, expected = run_episode(ServeClient("", TOKEN, transport=clean), env, episode, send_ids=False)
    assert counters == expected and counters["decisions"] >= 1


def test_client_reports_a_refusal_as_an_error(server, setup) -> None:
    _, http = server
    client = ServeClient("", "not-the-token", transport=http)
    with pytest.raises(ServeClientError, match="401") as err:
        client.open("bed", intrinsics_of(setup[2]))
    assert err.value.field == "authorization"


def test_serve_and_client_commands_fail_in_one_line_without_a_token(monkeypatch, tmp_path) -> None:
    from typer.testing import CliRunner

    from softnav.cli import app

    monkeypatch.delenv("SOFTNAV_SERVE_TOKEN", raising=False)
    runner = CliRunner()
    for args in (["serve", "--agent", "3d-policy"], ["client", "sim", "--url", "http://127.0.0.1:9"]):
        result = runner.invoke(app, [*args, "--preset", "micro"])
        assert result.exit_code == 2
        assert result.output.strip().splitlines() == [
            "error: no bearer token: set SOFTNAV_SERVE_TOKEN or pass --token-file FILE"
        ]
    (tmp_path / "token").write_text("abc\n")
    result = runner.invoke(
        app, ["serve", "--agent", "oracle", "--token-file", str(tmp_path / "token"), "--preset", "micro"]
    )
    assert result.exit_code == 2 and "cannot serve" in result.output and "abc" not in result.output
