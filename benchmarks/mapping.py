"""Speed of the agent's mapping: occupancy update, frontier detection, object-bank update.

A deterministic synthetic home (an 8 x 8 m room split by a wall with a 1 m door, six boxes of
furniture) is rendered analytically with numpy at the paper's embodiment (360 x 640 portrait,
hfov 42 degrees, camera 1.31 m up). The agent turns a full circle, walks through the door and
turns again; every frame is fused into a 480 x 480 map (5 cm cells) and the object bank, and
frontiers are detected after each frame; the geometric segmenter (`perception.segmenter=geometric`)
is timed on the same frames without their ids. Rendering is not timed.

    python benchmarks/mapping.py [--out FILE] [--stride N] [--repeats R]

The last line of output is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import platform
import time
from pathlib import Path

import numpy as np
from _output import emit  # benchmarks/ is on sys.path when a script runs

from softnav import geometry
from softnav.mapping.config import MappingConfig, PerceptionConfig
from softnav.mapping.frontiers import FrontierTracker
from softnav.mapping.object_bank import ObjectBank
from softnav.mapping.occupancy import OccupancyMap
from softnav.mapping.segmenter import GeometricSegmenter
from softnav.types import Frame

WIDTH, HEIGHT, HFOV, CAMERA_HEIGHT = 360, 640, math.radians(42.0), 1.31
ROOM_LO, ROOM_HI = (-4.0, 0.0, -4.0), (4.0, 2.6, 4.0)
BOXES = [  # (lo, hi, instance id); id 0 is structure
    ((-4.0, 0.0, -0.05), (-0.5, 2.6, 0.05), 0),
    ((0.5, 0.0, -0.05), (4.0, 2.6, 0.05), 0),
    ((-3.0, 0.0, 1.0), (-2.0, 0.8, 2.0), 11),
    ((2.0, 0.0, 2.5), (3.5, 0.45, 3.2), 12),
    ((1.5, 0.0, 0.4), (2.1, 1.0, 0.9), 13),
    ((-2.5, 0.0, -3.5), (-1.0, 0.75, -2.5), 14),
    ((2.5, 0.0, -2.0), (3.0, 1.8, -1.0), 15),
    ((-0.2, 0.0, -3.2), (0.2, 0.5, -2.8), 16),
]


def render(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Planar depth, instance ids and a flat colour per id, by ray/box intersection."""
    rays = geometry.Intrinsics(WIDTH, HEIGHT, HFOV).ray_directions().reshape(-1, 3)
    d = rays @ pose[:3, :3].T  # camera z = -1, so the ray parameter is planar depth
    o = pose[:3, 3]
    lo, hi = np.asarray(ROOM_LO), np.asarray(ROOM_HI)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(d > 0, (hi - o) / d, np.where(d < 0, (lo - o) / d, np.inf)).min(axis=1)
        ids = np.zeros(len(depth), np.int32)
        for box_lo, box_hi, ident in BOXES:
            t1, t2 = (np.asarray(box_lo) - o) / d, (np.asarray(box_hi) - o) / d
            near = np.nanmax(np.minimum(t1, t2), axis=1)
            far = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (far >= near) & (near > 0) & (near < depth)
            depth, ids = np.where(hit, near, depth), np.where(hit, ident, ids)
    depth = np.minimum(depth, 10.0).astype(np.float32).reshape(HEIGHT, WIDTH)
    ids = ids.reshape(HEIGHT, WIDTH)
    rgb = np.stack([(ids * 37) % 256, (ids * 91) % 256, (ids * 53 + 40) % 256], -1).astype(np.uint8)
    return depth, ids, rgb


def trajectory() -> list[tuple[np.ndarray, float, float]]:
    """(position, yaw, tilt): a full turn, a walk through the door, another full turn."""
    poses: list[tuple[np.ndarray, float, float]] = []
    start, end = np.array([0.0, 0.0, 2.0]), np.array([0.0, 0.0, -2.0])
    for k in range(12):
        poses.append((start, k * math.pi / 6, -math.radians(30) if k % 4 == 2 else 0.0))
    for k in range(1, 17):
        poses.append((start + (end - start) * k / 16, 0.0, 0.0))
    for k in range(1, 13):
        poses.append((end, k * math.pi / 6, -math.radians(30) if k % 4 == 2 else 0.0))
    return poses


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--stride", type=int, default=MappingConfig().pixel_stride)
    parser.add_argument("--repeats", type=int, default=3, help="runs over the trajectory; the fastest run counts")
    args = parser.parse_args()

    config = dataclasses.replace(MappingConfig(), pixel_stride=args.stride)
    frames = []
    for step, (position, yaw, tilt) in enumerate(trajectory()):
        pose = geometry.camera_to_world(position, yaw, tilt, CAMERA_HEIGHT)
        depth, ids, rgb = render(pose)
        frames.append(Frame(rgb=rgb, depth=depth, semantic=ids, camera_to_world=pose, hfov=HFOV, step=step))
    print(f"rendered {len(frames)} frames of {WIDTH}x{HEIGHT}")

    occ_ms, front_ms, bank_ms, seg_ms = [], [], [], []
    for _ in range(max(1, args.repeats)):
        occ = OccupancyMap(config, geometry.MapGrid.centered(np.zeros(3), config.resolution, 480), floor_y=0.0)
        tracker, bank = FrontierTracker(), ObjectBank(config)
        segmenter = GeometricSegmenter(PerceptionConfig(segmenter="geometric"))
        times = np.zeros((len(frames), 4))
        for i, frame in enumerate(frames):
            agent = frame.camera_to_world[:3, 3] - np.array([0.0, CAMERA_HEIGHT, 0.0])
            t0 = time.perf_counter()
            occ.update(frame)
            t1 = time.perf_counter()
            frontiers = tracker.update(occ, agent)
            t2 = time.perf_counter()
            bank.update(frame, frame.step, floor_y=0.0)
            t3 = time.perf_counter()
            segmenter.segment(dataclasses.replace(frame, semantic=None), floor_y=0.0)
            t4 = time.perf_counter()
            times[i] = (t1 - t0, t2 - t1, t3 - t2, t4 - t3)
        occ_ms.append(times[:, 0] * 1e3)
        front_ms.append(times[:, 1] * 1e3)
        bank_ms.append(times[:, 2] * 1e3)
        seg_ms.append(times[:, 3] * 1e3)
    # Per frame, the fastest of the repeats: the machine is shared, so this is the least noisy.
    occ_best, front_best, bank_best, seg_best = (
        np.min(np.stack(v), axis=0) for v in (occ_ms, front_ms, bank_ms, seg_ms)
    )

    def stats(values: np.ndarray) -> dict[str, float]:
        return {"median": round(float(np.median(values)), 3), "p90": round(float(np.percentile(values, 90)), 3)}

    result = {
        "benchmark": "mapping",
        "image": f"{WIDTH}x{HEIGHT}",
        "map_cells": "480x480",
        "resolution_m": config.resolution,
        "pixel_stride": config.pixel_stride,
        "frames": len(frames),
        "repeats": max(1, args.repeats),
        "occupancy_update_ms": stats(occ_best),
        "frontier_detection_ms": stats(front_best),
        "bank_update_ms": stats(bank_best),
        "geometric_segment_ms": stats(seg_best),
        "final_explored_m2": round(float(occ.grid.area_of(int(occ.explored.sum()))), 3),
        "final_frontiers": len(frontiers),
        "final_objects": len(bank),
        "python": platform.python_version(),
    }
    emit(result, args.out)


if __name__ == "__main__":
    main()
