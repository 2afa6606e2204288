"""Which renderer draws the frames: `sim.renderer` = auto | gl | embree.

`gl` (render_gl.GLRenderer) rasterises on an EGL OpenGL context, several times cheaper than
ray casting on a CPU and on the GPU where there is one; `embree` (render.Renderer) ray casts and
needs nothing but its wheel. Both return the same observations to within the tolerance
`tests/test_sim_render_gl.py` checks. `auto` takes gl where this process can make an EGL context
and says so once, on stderr, with the reason; otherwise it falls back to embree with a one-line
message. `gl` asked for and unavailable is an error of one line.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from softnav.geometry import Intrinsics
from softnav.sim.config import RENDERERS
from softnav.sim.render import Renderer
from softnav.sim.render_gl import GLRenderer, GLUnavailableError, gl_context
from softnav.sim.scene_mesh import SceneMesh

ANNOUNCED_ENV = "SOFTNAV_RENDERER_ANNOUNCED"  # inherited by spawned workers: they need not repeat it


class FrameRenderer(Protocol):
    """What the environment and the episode generator ask of a renderer."""

    def render(
        self,
        camera_to_world: np.ndarray,
        intrinsics: Intrinsics,
        rgb: bool = True,
        depth: bool = True,
        semantic: bool = True,
        min_depth: float = 0.0,
        max_depth: float = 10.0,
    ) -> dict[str, np.ndarray]: ...

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray: ...

    def close(self) -> None: ...


class RendererUnavailableError(ValueError):
    """`sim.renderer` names a renderer this machine cannot run."""


@dataclass(frozen=True)
class RendererChoice:
    name: str  # "gl" or "embree"
    reason: str


_CHOICES: dict[str, RendererChoice] = {}  # per process: setting -> what it resolved to


def choose_renderer(setting: str) -> RendererChoice:
    """What `sim.renderer = setting` means in this process (decided once, announced once for auto)."""
    if setting not in RENDERERS:
        raise ValueError(f"sim.renderer = {setting!r}: expected one of {', '.join(RENDERERS)}")
    if setting in _CHOICES:
        return _CHOICES[setting]
    if setting == "embree":
        choice = RendererChoice("embree", "sim.renderer=embree")
    else:
        try:
            description = gl_context().description
        except GLUnavailableError as err:
            if setting == "gl":
                raise RendererUnavailableError(
                    f"sim.renderer=gl: no OpenGL context on EGL ({err}); {err.remedy} or set sim.renderer=embree"
                ) from None
            reason = f"sim.renderer=auto: no OpenGL context on EGL ({err}); {err.remedy} to rasterise"
            choice = RendererChoice("embree", reason)
        else:
            choice = RendererChoice("gl", f"sim.renderer={setting}: rasterising on {description}")
        if setting == "auto":
            _announce(choice)
    _CHOICES[setting] = choice
    return choice


def _announce(choice: RendererChoice) -> None:
    line = f"softnav: frames by the {choice.name} renderer ({choice.reason})"
    if os.environ.get(ANNOUNCED_ENV) == choice.name:
        return  # the process that spawned this one said the same
    os.environ[ANNOUNCED_ENV] = choice.name
    print(line, file=sys.stderr, flush=True)


def make_renderer(mesh: SceneMesh, setting: str, threads: int | None = None) -> FrameRenderer:
    """The renderer `sim.renderer = setting` resolves to, built for `mesh`. `threads`: the CPU
    threads it may use (embree's ray casting, gl's `cast`, and llvmpipe's rasteriser)."""
    if threads is not None and setting != "embree":
        # llvmpipe's rasteriser threads, read when this process's context is made: one per worker
        # process when evaluation runs several (as embree's), llvmpipe's own default otherwise
        os.environ.setdefault("LP_NUM_THREADS", str(threads))
    if choose_renderer(setting).name == "gl":
        return GLRenderer(mesh, threads=threads)
    return Renderer(mesh, threads=threads)
