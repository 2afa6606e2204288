"""Many simulated robots against one `softnav serve` on loopback: decision latency, throughput,
and whether every robot's result lines equal those of its solo run (no session mixed up).

The server is `softnav serve` in its own process on 127.0.0.1 (a random free port, a random
token, no frame-rate cap: the simulator renders faster than a camera). Each robot is a thread of
this process running `softnav client sim`'s episode loop with its own simulator, on its own
episodes. Phase 1 runs every robot alone, one after another; phase 2 runs them all at once.

    python benchmarks/serve.py --checkpoint runs/encoder --robots 8 --episodes 1

Reported: p50/p95 seconds of the requests that returned a new decision (phase 2, and phase 1
for reference), requests and decisions per second of phase 2, and `identical`: every robot's
lines in phase 2 equal its solo lines. The last line of output is one JSON object.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import secrets
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from _output import emit  # benchmarks/ is on sys.path when a script runs

from softnav.config import load_config
from softnav.evaluate.evaluation import select_episodes
from softnav.serve.client import ServeClient, run_sim_client
from softnav.sim.benchmark import default_data_dir, ensure_benchmark, load_episodes
from softnav.sim.env import make_env


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def server(args: argparse.Namespace, token: str, port: int, log: Path) -> Iterator[str]:
    """`softnav serve` in a child process; yields its URL once healthy; stops it on exit."""
    sets = [*args.sets, "serve.max_frame_rate_hz=1000000", f"serve.port={port}", f"serve.max_sessions={args.robots}"]
    command = [sys.executable, "-m", "softnav.cli", "serve", "--agent", args.agent, "--preset", args.preset]
    command += ["--checkpoint", args.checkpoint] if args.checkpoint else []
    for item in sets:
        command += ["--set", item]
    env = dict(os.environ, SOFTNAV_SERVE_TOKEN=token, OMP_NUM_THREADS="1")
    with log.open("w") as out:
        child = subprocess.Popen(command, env=env, stdout=out, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            if child.poll() is not None:
                raise RuntimeError(f"softnav serve exited with {child.returncode}: {log.read_text()[-2000:]}")
            with contextlib.suppress(Exception):
                ServeClient(url, token, timeout=2).health()
                break
            if time.monotonic() > deadline:
                raise RuntimeError("softnav serve did not answer its health endpoint within 120 s")
            time.sleep(0.2)
        yield url
    finally:
        child.terminate()
        try:
            child.wait(timeout=20)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


def run_robots(
    url: str, token: str, cfg: Any, data_dir: Path, split: str, shares: list[list[Any]], out: Path, together: bool
) -> tuple[list[list[dict]], list[float], float, int]:
    """Every robot's episodes (at once, or one robot after another); lines, latencies, seconds, requests."""
    lines: list[list[dict]] = [[] for _ in shares]
    requests = [0 for _ in shares]
    latencies: list[list[float]] = [[] for _ in shares]
    errors: list[BaseException] = []

    def robot(i: int) -> None:
        try:
            env = make_env(cfg.sim, data_dir, render_threads=1)
            client = ServeClient(url, token)
            robot_out = out / f"robot{i}.jsonl"
            lines[i] = run_sim_client(client, env, shares[i], robot_out, cfg, split, data_dir, False, latencies[i])
            requests[i] = client.requests
        except BaseException as err:  # reported after the join
            errors.append(err)

    start = time.perf_counter()
    if together:
        threads = [threading.Thread(target=robot, args=(i,)) for i in range(len(shares))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    else:
        for i in range(len(shares)):
            robot(i)
    seconds = time.perf_counter() - start
    if errors:
        raise errors[0]
    return lines, [x for xs in latencies for x in xs], seconds, sum(requests)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent", default="3d-policy")
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--preset", default="micro")
    parser.add_argument("--split", default="val_seen")
    parser.add_argument("--robots", type=int, default=8)
    parser.add_argument("--episodes", type=int, default=1, help="per robot")
    parser.add_argument("--set", dest="sets", action="append", default=["perception.segmenter=geometric"])
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    cfg = load_config(args.preset, args.sets)
    data_dir = ensure_benchmark(default_data_dir(cfg), cfg, progress=False)
    episodes = select_episodes(load_episodes(Path(data_dir), args.split), None)
    need = args.robots * args.episodes
    if need > len(episodes):
        parser.error(f"--robots x --episodes = {need}, but {args.split} has {len(episodes)} episodes")
    shares = [episodes[i * args.episodes : (i + 1) * args.episodes] for i in range(args.robots)]
    token = secrets.token_hex(16)
    with tempfile.TemporaryDirectory() as tmp, server(args, token, free_port(), Path(tmp) / "serve.log") as url:
        solo, solo_lat, solo_s, solo_req = run_robots(
            url, token, cfg, Path(data_dir), args.split, shares, Path(tmp) / "solo", False
        )
        many, lat, seconds, requests = run_robots(
            url, token, cfg, Path(data_dir), args.split, shares, Path(tmp) / "many", True
        )
    decisions = sum(line["decisions"] for robot_lines in many for line in robot_lines)
    result = {
        "benchmark": "serve",
        "agent": args.agent,
        "preset": args.preset,
        "overrides": args.sets,
        "robots": args.robots,
        "episodes_per_robot": args.episodes,
        "identical": solo == many,
        "decision_latency_p50_s": float(np.percentile(lat, 50)),
        "decision_latency_p95_s": float(np.percentile(lat, 95)),
        "solo_decision_latency_p50_s": float(np.percentile(solo_lat, 50)),
        "solo_decision_latency_p95_s": float(np.percentile(solo_lat, 95)),
        "requests_per_s": requests / seconds,
        "decisions_per_s": decisions / seconds,
        "solo_requests_per_s": solo_req / solo_s,
        "seconds": seconds,
        "solo_seconds": solo_s,
        "cpus": os.cpu_count(),
    }
    emit(result, args.out)
    if not result["identical"]:
        sys.exit("a robot's lines differ between its solo run and the run with every robot at once")


if __name__ == "__main__":
    main()
