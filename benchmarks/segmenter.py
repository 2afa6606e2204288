"""Cost of the geometric segmenter (`perception.segmenter=geometric`) per frame, now and before.

The frames are those `scripts/tune_segmenter.py` scores: the start of one train-split episode
in each of the first train homes, four views 90 degrees apart, rendered at the preset's
resolution (tiny: 180 x 320). Each frame is segmented by the current segmenter and by the one
before the speed-up, read from git at `BEFORE` (so the ratio is measured in one run, on the
same frames, alternating the two); both are scored against the simulator's instance ids as the
tuning script scores them (recall at IoU >= 0.5, mean IoU), and their labels are compared pixel
by pixel. Rendering is not timed; CPU seconds of this process are.

    python benchmarks/segmenter.py [--preset tiny] [--frames 40] [--repeats 5] [--out FILE]

The last line of output is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType

import numpy as np
from _output import emit  # benchmarks/ is on sys.path when a script runs

from softnav.config import load_config
from softnav.mapping.segmenter import GeometricSegmenter, label_overlap
from softnav.policy.protocol import base_pose, frame_from_observations
from softnav.sim.benchmark import default_data_dir, ensure_benchmark, load_episodes
from softnav.sim.env import make_env
from softnav.types import TURN_LEFT, Frame

BEFORE = "5eb5c7dbab7d8e100d954a6bc8e07377230dbf56"  # the last commit with the earlier segmenter
ROOT = Path(__file__).resolve().parent.parent


def segmenter_before() -> ModuleType:
    """`softnav/mapping/segmenter.py` as it was at `BEFORE`, imported from git."""
    try:
        source = subprocess.run(
            ["git", "show", f"{BEFORE}:softnav/mapping/segmenter.py"], cwd=ROOT, check=True, capture_output=True
        ).stdout
    except (OSError, subprocess.CalledProcessError) as err:
        sys.exit(f"benchmarks/segmenter.py: needs the git history holding commit {BEFORE} ({err})")
    path = Path(tempfile.mkdtemp()) / "segmenter_before.py"
    path.write_bytes(source)
    spec = importlib.util.spec_from_file_location("segmenter_before", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def train_frames(preset: str, count: int) -> tuple[list[tuple[Frame, float]], int, object]:
    """`count` frames of train homes with their floor heights (4 per home), the ids' size floor, the config."""
    cfg = load_config(preset, ["perception.segmenter=geometric"])
    data_dir = ensure_benchmark(default_data_dir(cfg), cfg, progress=False)
    by_scene = {}
    for episode in load_episodes(Path(data_dir), "train"):
        by_scene.setdefault(episode.scene_id, episode)
    env = make_env(cfg.sim, data_dir)
    frames: list[tuple[Frame, float]] = []
    for episode in list(by_scene.values())[: math.ceil(count / 4)]:
        obs = env.reset(episode)
        floor_y = float(base_pose(obs, cfg.sim.camera_height)[0][1])
        for turn in range(4):
            if len(frames) < count:
                frames.append((frame_from_observations(obs, env.hfov), floor_y))
            for _ in range(3 if turn < 3 else 0):
                obs = env.step(TURN_LEFT)
    return frames, cfg.mapping.min_object_pixels * 4, cfg


def segment_all(segmenter: object, frames: list[tuple[Frame, float]]) -> tuple[list[np.ndarray], float]:
    """Labels of every frame (a new episode every 4 frames, as they were taken) and CPU s per frame."""
    out = []
    started = time.process_time()
    for i, (frame, floor_y) in enumerate(frames):
        if i % 4 == 0:
            segmenter.reset()  # type: ignore[attr-defined]
        out.append(segmenter.segment(frame, floor_y))  # type: ignore[attr-defined]
    return out, (time.process_time() - started) / len(frames)


def quality(labels: list[np.ndarray], frames: list[tuple[Frame, float]], min_pixels: int) -> dict[str, float]:
    scores = [label_overlap(p, f.semantic, min_pixels) for p, (f, _) in zip(labels, frames, strict=True)]
    return {k: round(float(np.nanmean([s[k] for s in scores])), 4) for k in ("recall", "mean_iou", "on_structure")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=5, help="passes over the frames per segmenter (median kept)")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    frames, min_pixels, cfg = train_frames(args.preset, args.frames)
    before = segmenter_before().GeometricSegmenter(cfg.perception)  # type: ignore[attr-defined]
    now = GeometricSegmenter(cfg.perception)  # type: ignore[attr-defined]
    seconds: dict[str, list[float]] = {"before": [], "now": []}
    for _ in range(args.repeats):  # alternate, so that a busy spell of the machine hits both
        labels_before, s = segment_all(before, frames)
        seconds["before"].append(s)
        labels_now, s = segment_all(now, frames)
        seconds["now"].append(s)
    differ = sum(int((a != b).sum()) for a, b in zip(labels_before, labels_now, strict=True))
    ms_before, ms_now = (1e3 * float(np.median(seconds[k])) for k in ("before", "now"))
    height, width = frames[0][0].depth.shape
    result = {
        "benchmark": "segmenter",
        "preset": args.preset,
        "frame": f"{width}x{height}",
        "stride": cfg.perception.stride,  # type: ignore[attr-defined]
        "frames": len(frames),
        "repeats": args.repeats,
        "before_commit": BEFORE,
        "ms_per_frame_before": round(ms_before, 2),
        "ms_per_frame_now": round(ms_now, 2),
        "speedup": round(ms_before / ms_now, 2),
        "pixels_that_differ": differ,
        "quality_before": quality(labels_before, frames, min_pixels),
        "quality_now": quality(labels_now, frames, min_pixels),
        "python": platform.python_version(),
    }
    emit(result, args.out)


if __name__ == "__main__":
    main()
