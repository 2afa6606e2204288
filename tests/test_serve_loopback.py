"""`softnav serve` on loopback: the same episodes through `client sim` and `softnav eval` give
identical result lines; a recording made by the simulator replays to the same commands."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from _serve_helpers import GEOMETRIC, TOKEN, config, serving, small_encoder_checkpoint, unthrottled
from conftest import MICRO_OVERRIDES
from starlette.testclient import TestClient

from softnav.evaluate.evaluation import evaluate, plan_eval, select_episodes
from softnav.evaluate.results import RunMismatchError, read_header
from softnav.serve.app import create_app
from softnav.serve.client import ServeClient, run_sim_client
from softnav.serve.realsense import replay
from softnav.serve.recording import Recording
from softnav.serve.sessions import build_manager
from softnav.sim.benchmark import load_episodes
from softnav.sim.env import NavEnv, SceneStore

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> str:
    return str(small_encoder_checkpoint(tmp_path_factory.mktemp("run")))


def eval_lines(overrides: list[str], data_dir: Path, agent: str, checkpoint: str, n: int, out: Path) -> list[dict]:
    cfg = config(overrides)
    plan = plan_eval(cfg, "micro", overrides, data_dir, "val_seen", agent, n, out, 1, checkpoint=checkpoint)
    return evaluate(plan, progress=False)[1]


def client_lines(
    http: object, overrides: list[str], data_dir: Path, n: int, out: Path, ids: bool, record: Path | None = None
) -> list[dict]:  # fmt: skip
    cfg = config(overrides)
    client = ServeClient(
        http if isinstance(http, str) else "", TOKEN, transport=None if isinstance(http, str) else http
    )
    env = NavEnv(cfg.sim, SceneStore(data_dir / "homes", cfg.sim))
    episodes = select_episodes(load_episodes(data_dir, "val_seen"), n)
    return run_sim_client(client, env, episodes, out, cfg, "val_seen", data_dir, send_ids=ids, record_dir=record)


def test_client_sim_over_http_equals_eval_for_the_3d_policy(micro_benchmark, checkpoint, tmp_path) -> None:
    _, data_dir = micro_benchmark
    expected = eval_lines(GEOMETRIC, data_dir, "3d-policy", checkpoint, 2, tmp_path / "eval.jsonl")
    manager = build_manager(config(GEOMETRIC), "3d-policy", checkpoint, unthrottled(config(GEOMETRIC)))
    with serving(create_app(manager, TOKEN)) as url:
        got = client_lines(url, GEOMETRIC, data_dir, 2, tmp_path / "client.jsonl", ids=False)
    assert got == expected
    # a full results file: the header `softnav eval` writes for the same run
    assert read_header(tmp_path / "client.jsonl")["run"] == read_header(tmp_path / "eval.jsonl")["run"]
    assert all(line["extra"]["segmenter"] == "geometric" for line in got)
    assert any(line["decisions"] > 1 for line in got)  # the episodes exercise drives, not only a stop


def test_client_sim_with_instance_ids_equals_eval_for_nearest_frontier(micro_benchmark, checkpoint, tmp_path) -> None:
    _, data_dir = micro_benchmark
    overrides = [*MICRO_OVERRIDES, "eval.recogniser=encoder"]  # ground-truth segmentation: ids are sent
    expected = eval_lines(overrides, data_dir, "nearest-frontier", checkpoint, 1, tmp_path / "eval.jsonl")
    cfg = config(overrides)
    with TestClient(create_app(build_manager(cfg, "nearest-frontier", checkpoint, unthrottled(cfg)), TOKEN)) as http:
        got = client_lines(http, overrides, data_dir, 1, tmp_path / "client.jsonl", ids=True)
        assert got == expected
        # eval's file and the client's are one run's: the client resumes eval's file, running nothing
        before = (tmp_path / "eval.jsonl").read_bytes()
        assert client_lines(http, overrides, data_dir, 1, tmp_path / "eval.jsonl", ids=True) == expected
        assert (tmp_path / "eval.jsonl").read_bytes() == before
        # ... and refuses a file of another run, or one without a header, as eval does
        header, *lines = (tmp_path / "client.jsonl").read_text().splitlines(keepends=True)
        other = json.loads(header)
        other["run"]["checkpoint"] = "0" * 16
        (tmp_path / "other.jsonl").write_text(json.dumps(other) + "\n" + "".join(lines))
        with pytest.raises(RunMismatchError, match=r"holds another run .*checkpoint is '0000000000000000' there"):
            client_lines(http, overrides, data_dir, 1, tmp_path / "other.jsonl", ids=True)
        (tmp_path / "legacy.jsonl").write_text("".join(lines))
        with pytest.raises(RunMismatchError, match="no run header"):
            client_lines(http, overrides, data_dir, 1, tmp_path / "legacy.jsonl", ids=True)
        assert (tmp_path / "legacy.jsonl").read_text() == "".join(lines)


def test_a_recording_of_the_simulator_replays_to_the_same_commands(micro_benchmark, checkpoint, tmp_path) -> None:
    _, data_dir = micro_benchmark
    cfg = config(GEOMETRIC)
    with TestClient(create_app(build_manager(cfg, "3d-policy", checkpoint, unthrottled(cfg)), TOKEN)) as http:
        lines = client_lines(
            http, GEOMETRIC, data_dir, 1, tmp_path / "client.jsonl", ids=False, record=tmp_path / "rec"
        )
        recording = Recording.open(tmp_path / "rec" / lines[0]["episode_id"])
        recorded, answered, counters = replay(ServeClient("", TOKEN, transport=http), recording)
    assert answered == recorded and recorded[-1] == "done"
    assert counters is not None and counters["decisions"] == lines[0]["decisions"]


def softnav_checkpoint(root: Path) -> Path:
    """A SoftNav checkpoint of random parts, as the SFT trainer writes it."""
    from _train_helpers import write_random_checkpoint

    return write_random_checkpoint(root, config([*GEOMETRIC, "decision.constrained=true"]))


def test_client_sim_equals_eval_for_softnav(micro_benchmark, tmp_path) -> None:
    _, data_dir = micro_benchmark
    overrides = [*GEOMETRIC, "decision.constrained=true"]
    root = str(softnav_checkpoint(tmp_path / "softnav"))
    expected = eval_lines(overrides, data_dir, "softnav", root, 1, tmp_path / "eval.jsonl")
    cfg = config(overrides)
    with TestClient(create_app(build_manager(cfg, "softnav", root, unthrottled(cfg)), TOKEN)) as http:
        got = client_lines(http, overrides, data_dir, 1, tmp_path / "client.jsonl", ids=False)
    assert got == expected and got[0]["agent"] == "softnav"
    assert read_header(tmp_path / "client.jsonl")["run"] == read_header(tmp_path / "eval.jsonl")["run"]
