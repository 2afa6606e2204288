"""Frames per second of the embedded simulator's renderers at the paper's and the tiny preset's sizes.

A 6-room home (the project's generator when it imports, else a 3 x 2 grid of furnished box rooms)
is rendered at hfov 42 degrees, portrait 180 x 320 (tiny) and 360 x 640 (paper), from random
navigable poses, by the default renderer (`sim.renderer=auto`: the rasteriser where an EGL context
can be made) and by the embree ray caster, in the same run: RGB + depth + instance ids together,
and at 360 x 640 each output alone. The two renderers are timed in alternating rounds and each
figure is the median round, so a change in the machine's load hits both alike. Also the raw
ray-cast rate of embreex (1 thread and the renderer's threads) and, when installed, Open3D's
RaycastingScene on the same rays. Wall-clock figures depend on what else the machine runs; the
load average is recorded with them, and the process's CPU time per frame (all its threads) beside
the wall time: on a machine shared with other jobs the CPU figures are the ones to compare.

    python benchmarks/render.py [--out FILE] [--frames N] [--rounds R] [--threads T] [--seed S]

The last line of output is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from _output import emit  # benchmarks/ is on sys.path when a script runs

from softnav.geometry import Intrinsics, camera_to_world
from softnav.sim.config import HomeConfig, SimConfig
from softnav.sim.navigation import NavGrid
from softnav.sim.render import Renderer
from softnav.sim.renderers import choose_renderer, make_renderer
from softnav.sim.scene_mesh import SceneMesh

SIZES = {"180x320": (180, 320), "360x640": (360, 640)}
TARGET_FPS = {"180x320": 300.0, "360x640": 150.0}  # RGB + depth + ids, the default renderer
ALONE = {"rgb": {"depth": False, "semantic": False}, "depth": {"rgb": False, "semantic": False},
         "semantic": {"rgb": False, "depth": False}}  # fmt: skip


def six_room_home(seed: int) -> tuple[SceneMesh, str]:
    """The generator's 6-room home if it imports, else the tests' box home; and which was used."""
    try:
        from softnav.sim.homes import generate_home
        from softnav.sim.mesh import build_mesh
    except ImportError:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
        from _sim_boxes import six_rooms

        return six_rooms(seed), "box fallback (tests/_sim_boxes.six_rooms)"
    spec = generate_home("bench-render", "train", seed, HomeConfig(min_rooms=6, max_rooms=6))
    return build_mesh(spec), f"softnav.sim.homes.generate_home ({len(spec.rooms)} rooms)"


def timed(fn, repeats: int) -> tuple[float, float]:
    """(wall seconds, process CPU seconds) per call, after one warm-up call."""
    fn()
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - wall) / repeats, (time.process_time() - cpu) / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--frames", type=int, default=30, help="frames per round and renderer (gl: 10x as many)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.frames < 1 or args.rounds < 1:
        parser.error(f"--frames and --rounds must be >= 1, got {args.frames} and {args.rounds}")

    sim = SimConfig()
    mesh, source = six_room_home(args.seed)
    nav = NavGrid.from_mesh(mesh, sim.nav_cell, sim.agent_radius, sim.agent_height)
    rng = np.random.default_rng(args.seed)
    poses = [
        camera_to_world(nav.random_point(rng), float(rng.uniform(-math.pi, math.pi)), 0.0, sim.camera_height)
        for _ in range(max(args.frames, 10))
    ]
    choice = choose_renderer("auto")
    renderers = {
        "default": make_renderer(mesh, "auto", threads=args.threads),
        "embree": Renderer(mesh, threads=args.threads),
    }
    frames = {"default": args.frames * (10 if choice.name == "gl" else 1), "embree": args.frames}
    results: dict[str, object] = {
        "benchmark": "render",
        "scene": source,
        "faces": len(mesh.faces),
        "default_renderer": choice.name,
        "default_renderer_reason": choice.reason,
        "embree_threads": renderers["embree"].threads,
        "rounds": args.rounds,
        "cpu_count": os.cpu_count(),
        "load_average_1m_before": round(os.getloadavg()[0], 2),
        "python": platform.python_version(),
    }
    cases = [(size, "rgb_depth_semantic", {}) for size in SIZES] + [("360x640", n, f) for n, f in ALONE.items()]
    for size, mode, flags in cases:
        intrinsics = Intrinsics(*SIZES[size], math.radians(sim.hfov_deg))
        rounds: dict[str, list[tuple[float, float]]] = {name: [] for name in renderers}
        for _ in range(args.rounds):
            for name, renderer in renderers.items():
                index = itertools.count()

                def one(renderer=renderer, index=index, flags=flags, intrinsics=intrinsics) -> None:
                    pose = poses[next(index) % len(poses)]
                    renderer.render(pose, intrinsics, max_depth=sim.max_depth, **flags)

                rounds[name].append(timed(one, frames[name]))
        for name, measured in rounds.items():
            wall = statistics.median(w for w, _ in measured)
            cpu = statistics.median(c for _, c in measured)
            key = f"{name}_{size}_{mode}"
            results[f"{key}_fps"] = round(1.0 / wall, 1)
            results[f"{key}_ms"] = round(1000 * wall, 2)
            results[f"{key}_cpu_ms"] = round(1000 * cpu, 2)
            results[f"{key}_frames_per_cpu_s"] = round(1.0 / cpu, 1)  # what the load average cannot take away
        if mode == "rgb_depth_semantic":
            default_fps = results[f"default_{size}_{mode}_fps"]
            results[f"speedup_{size}"] = round(default_fps / results[f"embree_{size}_{mode}_fps"], 1)
            results[f"default_{size}_target_fps"] = TARGET_FPS[size]
            results[f"default_{size}_meets_target"] = bool(default_fps >= TARGET_FPS[size])
    intrinsics = Intrinsics(*SIZES["360x640"], math.radians(sim.hfov_deg))
    results.update(raycast_rates(mesh, poses[0], intrinsics, renderers["embree"].threads))
    results["load_average_1m_after"] = round(os.getloadavg()[0], 2)
    for renderer in renderers.values():
        renderer.close()
    emit(results, args.out)


def raycast_rates(mesh: SceneMesh, pose: np.ndarray, intrinsics: Intrinsics, threads: int) -> dict[str, float]:
    """Million rays per second for one frame's rays: embreex alone and in threads, Open3D if present."""
    from concurrent.futures import ThreadPoolExecutor

    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh

    directions = np.ascontiguousarray(intrinsics.ray_directions().reshape(-1, 3) @ pose[:3, :3].T, np.float32)
    origins = np.ascontiguousarray(np.broadcast_to(pose[:3, 3], directions.shape), np.float32)
    n = len(directions)
    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene, np.ascontiguousarray(mesh.vertices, np.float32), np.ascontiguousarray(mesh.faces, np.int32))
    out: dict[str, float] = {}
    wall, _ = timed(lambda: scene.run(origins, directions, output=1), 5)
    out["embreex_1thread_mrays_s"] = round(n / wall / 1e6, 2)
    bounds = np.linspace(0, n, threads + 1).astype(int)
    pool = ThreadPoolExecutor(threads)

    def split() -> None:
        jobs = [
            pool.submit(scene.run, origins[a:b], directions[a:b], None, "INTERSECT", 1)
            for a, b in itertools.pairwise(bounds)
        ]
        for job in jobs:
            job.result()

    wall, _ = timed(split, 5)
    out[f"embreex_{threads}threads_mrays_s"] = round(n / wall / 1e6, 2)
    pool.shutdown()
    try:
        import open3d as o3d
    except ImportError:
        out["open3d"] = "not installed"  # type: ignore[assignment]
        return out
    o3d_scene = o3d.t.geometry.RaycastingScene()
    o3d_scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(mesh.faces, np.uint32)),
    )
    rays = o3d.core.Tensor(np.concatenate([origins, directions], axis=1))
    wall, _ = timed(lambda: o3d_scene.cast_rays(rays, nthreads=1)["t_hit"].numpy(), 5)
    out["open3d_1thread_mrays_s"] = round(n / wall / 1e6, 2)
    wall, _ = timed(lambda: o3d_scene.cast_rays(rays, nthreads=threads)["t_hit"].numpy(), 5)
    out[f"open3d_{threads}threads_mrays_s"] = round(n / wall / 1e6, 2)
    return out


if __name__ == "__main__":
    main()
