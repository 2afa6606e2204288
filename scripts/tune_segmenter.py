"""Score the geometric segmenter against the simulator's instance ids on frames of train homes.

Settings of `perception.*` are chosen here, on train homes only (never a validation split):
`python scripts/tune_segmenter.py --frames 24 --set perception.chroma_jump=0.03`. Prints one
JSON object: per-frame recall (true instances recovered at IoU >= 0.5), mean IoU, and the share
of predicted pixels that lie on floor, walls or ceiling.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from softnav.config import load_config
from softnav.mapping.segmenter import GeometricSegmenter, label_overlap
from softnav.policy.protocol import base_pose, frame_from_observations
from softnav.sim.benchmark import default_data_dir, ensure_benchmark, load_episodes
from softnav.sim.env import NavEnv, SceneStore
from softnav.types import TURN_LEFT


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--frames", type=int, default=24, help="frames: 4 turns of 90 degrees at each start")
    parser.add_argument("--set", dest="sets", action="append", default=[])
    args = parser.parse_args()
    cfg = load_config(args.preset, args.sets)
    data_dir = ensure_benchmark(default_data_dir(cfg), cfg, progress=False)
    episodes = load_episodes(Path(data_dir), "train")
    by_scene = {}
    for e in episodes:
        by_scene.setdefault(e.scene_id, e)
    env = NavEnv(cfg.sim, SceneStore(Path(data_dir) / "homes", cfg.sim))
    seg = GeometricSegmenter(cfg.perception)
    scores = []
    for episode in list(by_scene.values())[: math.ceil(args.frames / 4)]:
        obs = env.reset(episode)
        floor_y = float(base_pose(obs, cfg.sim.camera_height)[0][1])
        seg.reset()
        for turn in range(4):
            if len(scores) >= args.frames:
                break
            frame = frame_from_observations(obs, env.hfov)
            predicted = seg.segment(frame, floor_y)
            scores.append(label_overlap(predicted, frame.semantic, cfg.mapping.min_object_pixels * 4))
            for _ in range(3 if turn < 3 else 0):
                obs = env.step(TURN_LEFT)
    keys = scores[0].keys()
    out = {k: float(np.nanmean([s[k] for s in scores])) for k in keys}
    out["frames"] = len(scores)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
