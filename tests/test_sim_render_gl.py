"""The rasterising renderer against the ray caster on a generated home, and how one is chosen."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from _gl import gl_or_skip
from _sim_boxes import two_rooms

from softnav.geometry import Intrinsics, camera_to_world
from softnav.sim.config import HomeConfig, SimConfig
from softnav.sim.homes import generate_home
from softnav.sim.mesh import build_mesh
from softnav.sim.navigation import NavGrid
from softnav.sim.render import Renderer
from softnav.sim.render_gl import GLRenderer
from softnav.sim.renderers import ANNOUNCED_ENV

ROOT = Path(__file__).resolve().parents[1]
SIM = SimConfig()
SIZES = [Intrinsics(180, 320, math.radians(SIM.hfov_deg)), Intrinsics(360, 640, math.radians(SIM.hfov_deg))]
# glvnd's loader reads EGL vendors from this list only: pointing it at nothing is a machine without EGL
NO_EGL = {"__EGL_VENDOR_LIBRARY_FILENAMES": "/nonexistent/egl_vendor.json"}


@pytest.fixture(scope="module")
def home() -> tuple[Renderer, GLRenderer, list[np.ndarray]]:
    gl_or_skip()
    mesh = build_mesh(generate_home("agree", "val_seen", 3, HomeConfig(min_rooms=6, max_rooms=6)))
    nav = NavGrid.from_mesh(mesh, SIM.nav_cell, SIM.agent_radius, SIM.agent_height)
    rng = np.random.default_rng(0)
    tilts = [0.0, math.radians(-30.0), math.radians(30.0)]  # the agent's look-down / look-up steps
    poses = [
        camera_to_world(nav.random_point(rng), float(rng.uniform(-math.pi, math.pi)), tilts[i % 3], SIM.camera_height)
        for i in range(9)
    ]
    return Renderer(mesh, threads=1), GLRenderer(mesh, threads=1), poses


@pytest.mark.parametrize("intrinsics", SIZES, ids=lambda k: f"{k.width}x{k.height}")
def test_gl_and_embree_agree_on_a_generated_home(home, intrinsics: Intrinsics) -> None:
    embree, gl, poses = home
    seen_objects = 0
    for index, pose in enumerate(poses):
        a = embree.render(pose, intrinsics, max_depth=SIM.max_depth)
        b = gl.render(pose, intrinsics, max_depth=SIM.max_depth)
        for key in a:
            assert a[key].shape == b[key].shape and a[key].dtype == b[key].dtype, key
        da, db = a["depth"][..., 0], b["depth"][..., 0]
        both = (da < SIM.max_depth) & (db < SIM.max_depth)
        assert both.mean() > 0.5, f"pose {index}: most pixels should hit something inside a home"
        assert (np.abs(da - db)[both] <= 0.01).mean() >= 0.99, f"pose {index}: depth"
        assert ((da >= SIM.max_depth) == (db >= SIM.max_depth)).mean() >= 0.99, f"pose {index}: misses"
        assert (a["semantic"] == b["semantic"]).mean() >= 0.99, f"pose {index}: instance ids"
        objects = a["semantic"] > 0
        seen_objects += int(objects.sum())
        if objects.any():
            assert (a["semantic"] == b["semantic"])[objects].mean() >= 0.97, f"pose {index}: ids on objects"
        diff = a["rgb"].astype(np.float64) - b["rgb"].astype(np.float64)
        assert np.abs(diff.mean(axis=(0, 1))).max() < 1.0, f"pose {index}: mean colour"
        assert np.abs(diff).mean() < 2.0, f"pose {index}: mean absolute colour difference"
    assert seen_objects > 0.05 * len(poses) * intrinsics.width * intrinsics.height  # not only walls and floor


def test_cast_is_the_ray_casters(home) -> None:
    embree, gl, poses = home
    rng = np.random.default_rng(1)
    origins = np.repeat(poses[0][:3, 3][None], 500, axis=0)
    directions = rng.normal(size=(500, 3))
    assert np.array_equal(gl.cast(origins, directions), embree.cast(origins, directions))


def test_scenes_sharing_the_context_do_not_disturb_each_other() -> None:
    gl_or_skip()
    pose = camera_to_world(np.array([2.0, 0.0, 3.4]), 0.0, math.radians(-30.0), 1.31)
    first, second = GLRenderer(two_rooms()), GLRenderer(two_rooms(with_table=False))
    a = first.render(pose, SIZES[0])
    b = second.render(pose, SIZES[0])
    small = first.render(pose, Intrinsics(90, 160, SIZES[0].hfov))
    again = first.render(pose, SIZES[0])
    assert (a["semantic"] == 1).sum() > 1000 and not (b["semantic"] == 1).any()
    assert small["rgb"].shape == (160, 90, 3)
    for key in a:
        assert np.array_equal(a[key], again[key]), key
    second.close()
    assert np.array_equal(first.render(pose, SIZES[0])["depth"], a["depth"])


def test_a_frame_drawn_in_another_thread_is_the_same() -> None:
    gl_or_skip()
    renderer = GLRenderer(two_rooms())
    pose = camera_to_world(np.array([1.0, 0.0, 3.5]), math.radians(-40.0), math.radians(-10.0), 1.31)
    here = renderer.render(pose, SIZES[0])
    there: dict = {}
    thread = threading.Thread(target=lambda: there.update(renderer.render(pose, SIZES[0])))
    thread.start()
    thread.join()
    for key in here:
        assert np.array_equal(here[key], there[key]), key


def _python(code: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """Run `code` in a fresh interpreter that has not heard this process announce its renderer."""
    inherited = {k: v for k, v in os.environ.items() if k != ANNOUNCED_ENV}
    return subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        env={**inherited, "PYTHONPATH": str(ROOT), **(env or {})},
    )


def test_auto_announces_its_choice_once_and_spawned_workers_stay_quiet() -> None:
    code = """
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor
from _sim_boxes import two_rooms
from softnav.sim.renderers import choose_renderer, make_renderer

if __name__ == "__main__":
    first = choose_renderer("auto").name
    make_renderer(two_rooms(), "auto"), make_renderer(two_rooms(), "auto")
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:  # as evaluation's workers
        print(first, pool.submit(choose_renderer, "auto").result(timeout=120).name)
"""
    done = _python(code, {"PYTHONPATH": f"{ROOT}{os.pathsep}{ROOT / 'tests'}"})
    assert done.returncode == 0, done.stderr
    parent, child = done.stdout.split()
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"softnav: frames by the {parent} renderer (sim.renderer=auto"), lines
    assert child == parent


def test_auto_without_egl_falls_back_to_embree_in_one_line() -> None:
    code = "from softnav.sim.renderers import choose_renderer; print(choose_renderer('auto').name)"
    done = _python(code, NO_EGL)
    assert done.returncode == 0, done.stderr
    if done.stdout.strip() == "gl":
        pytest.skip("this machine's libEGL does not read __EGL_VENDOR_LIBRARY_FILENAMES (not glvnd)")
    assert done.stdout.strip() == "embree"
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "embree" in lines[0] and "no OpenGL context on EGL" in lines[0], lines
    assert "libegl-mesa0" in lines[0]


def test_gl_asked_for_without_egl_is_a_one_line_cli_error(micro_benchmark) -> None:
    from conftest import MICRO_OVERRIDES

    _, data_dir = micro_benchmark
    sets = [arg for item in [*MICRO_OVERRIDES, "sim.renderer=gl"] for arg in ("--set", item)]
    args = ["--agent", "oracle", "--split", "val_seen", "--episodes", "1", "--workers", "1"]
    code = "import sys; from softnav.cli import app; sys.argv[0] = 'softnav'; app()"
    done = subprocess.run(
        [sys.executable, "-c", code, "eval", *args, "--preset", "micro", *sets, "--data-dir", str(data_dir),
         "--out", str(data_dir.parent / "gl-error.jsonl")],
        capture_output=True, text=True, timeout=300, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT), **NO_EGL},
    )  # fmt: skip
    if done.returncode == 0:
        pytest.skip("this machine's libEGL does not read __EGL_VENDOR_LIBRARY_FILENAMES (not glvnd)")
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert lines[0].startswith("error: sim.renderer=gl: no OpenGL context on EGL") and "sim.renderer=embree" in lines[0]


def test_an_unknown_renderer_is_a_config_error_naming_the_setting() -> None:
    from softnav._configbase import ConfigError
    from softnav.config import load_config
    from softnav.sim.renderers import choose_renderer

    with pytest.raises(ConfigError, match=r"sim\.renderer = 'vulkan'; expected one of auto, gl, embree"):
        load_config("micro", ["sim.renderer=vulkan"])
    with pytest.raises(ValueError, match=r"sim\.renderer = 'vulkan'"):
        choose_renderer("vulkan")
    assert load_config("micro").sim.renderer == "auto"
