"""Frames per second of the embedded simulator's renderer at the paper's embodiment.

A 6-room home (the project's generator when it imports, else a 3 x 2 grid of furnished box rooms)
is rendered at 360 x 640 portrait, hfov 42 degrees, from random navigable poses: RGB + depth +
instance ids together, then each alone. Also the raw ray-cast rate of embreex (1 thread and the
renderer's threads) and, when installed, Open3D's RaycastingScene on the same rays. Wall-clock
figures depend on what else the machine runs; the load average is recorded with them.

    python benchmarks/render.py [--out FILE] [--frames N] [--threads T] [--seed S]

The last line of output is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from _output import emit  # benchmarks/ is on sys.path when a script runs

from softnav.geometry import Intrinsics, camera_to_world
from softnav.sim.config import HomeConfig, SimConfig
from softnav.sim.navigation import NavGrid
from softnav.sim.render import Renderer
from softnav.sim.scene_mesh import SceneMesh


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
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.frames < 1:
        parser.error(f"--frames must be >= 1, got {args.frames}")

    sim = SimConfig()
    mesh, source = six_room_home(args.seed)
    nav = NavGrid.from_mesh(mesh, sim.nav_cell, sim.agent_radius, sim.agent_height)
    rng = np.random.default_rng(args.seed)
    poses = [
        camera_to_world(nav.random_point(rng), float(rng.uniform(-math.pi, math.pi)), 0.0, sim.camera_height)
        for _ in range(args.frames)
    ]
    intrinsics = Intrinsics(sim.width, sim.height, math.radians(sim.hfov_deg))
    renderer = Renderer(mesh, threads=args.threads)
    modes = {
        "rgb_depth_semantic": {},
        "rgb": {"depth": False, "semantic": False},
        "depth": {"rgb": False, "semantic": False},
        "semantic": {"rgb": False, "depth": False},
    }
    results: dict[str, object] = {
        "benchmark": "render",
        "scene": source,
        "faces": len(mesh.faces),
        "resolution": f"{sim.width}x{sim.height}",
        "threads": renderer.threads,
        "cpu_count": os.cpu_count(),
        "load_average_1m_before": round(os.getloadavg()[0], 2),
        "python": platform.python_version(),
    }
    for name, flags in modes.items():
        index = iter(range(10**9))

        def one(flags: dict = flags, index=index) -> None:
            renderer.render(poses[next(index) % len(poses)], intrinsics, max_depth=sim.max_depth, **flags)

        wall, cpu = timed(one, args.frames)
        results[f"{name}_fps"] = round(1.0 / wall, 2)
        results[f"{name}_ms"] = round(1000 * wall, 2)
        results[f"{name}_cpu_ms"] = round(1000 * cpu, 2)
    results.update(raycast_rates(mesh, poses[0], intrinsics, renderer.threads))
    results["load_average_1m_after"] = round(os.getloadavg()[0], 2)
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
