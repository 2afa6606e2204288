"""Environment steps per second of the embedded simulator, with and without rendering.

A generated 6-room home at a preset's resolution (360x640 for `paper`, 180x320 for `tiny`); the
agent takes random navigation actions. `observe=True` renders RGB + depth + ids every step, as an
agent that maps every step does; `observe=False` is what the path follower's drive costs when the
agent needs no frame.

    python benchmarks/env.py [--preset paper|tiny] [--steps N] [--out FILE]

The last line of output is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

import numpy as np
from _output import emit  # benchmarks/ is on sys.path when a script runs

from softnav.config import load_config
from softnav.sim.env import NavEnv, build_scene
from softnav.sim.homes import generate_home
from softnav.types import MOVE_FORWARD, TURN_LEFT, TURN_RIGHT, EpisodeSpec, GoalInstance, Pose


class _OneScene:
    """A scene store holding one in-memory home (the benchmark writes no files)."""

    def __init__(self, scene) -> None:
        self.scene = scene

    def get(self, scene_id: str):
        return self.scene


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    cfg = load_config(args.preset, ["sim.max_steps=100000"], seed=args.seed)
    spec = generate_home("bench-env", "train", args.seed, dataclasses.replace(cfg.homes, min_rooms=6, max_rooms=6))
    scene = build_scene(spec, cfg.sim)
    rng = np.random.default_rng(args.seed)
    start = scene.nav.random_point(rng)
    goal = scene.nav.random_point(rng)
    episode = EpisodeSpec(
        episode_id="bench", scene_id=spec.scene_id, split="train", start_position=tuple(start),
        start_rotation=tuple(Pose(tuple(start), 0.0).rotation), object_category="bench",
        geodesic_distance=float(scene.nav.geodesic_distance(start, goal[None])),
        goals=[GoalInstance(object_id=1, position=goal, view_points=goal[None])],
    )  # fmt: skip
    env = NavEnv(cfg.sim, _OneScene(scene))  # type: ignore[arg-type]
    actions = rng.choice([MOVE_FORWARD, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT], size=args.steps)
    results: dict[str, object] = {
        "benchmark": "env",
        "preset": args.preset,
        "resolution": f"{cfg.sim.width}x{cfg.sim.height}",
        "hfov_deg": cfg.sim.hfov_deg,
        "rooms": len(spec.rooms),
        "faces": len(scene.mesh.faces),
        "cpu_count": os.cpu_count(),
        "load_average_1m_before": round(os.getloadavg()[0], 2),
    }
    for observe in (True, False):
        env.reset(episode, observe=observe)
        began = time.perf_counter()
        for action in actions:
            env.step(int(action), observe=observe)
        elapsed = time.perf_counter() - began
        key = "observed" if observe else "blind"
        results[f"{key}_steps_per_s"] = round(args.steps / elapsed, 1)
        results[f"{key}_ms_per_step"] = round(1000 * elapsed / args.steps, 2)
    results["load_average_1m_after"] = round(os.getloadavg()[0], 2)
    emit(results, args.out)


if __name__ == "__main__":
    main()
