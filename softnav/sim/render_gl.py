"""Rasterising renderer: RGB, planar depth and instance ids in one OpenGL pass (moderngl on EGL).

It draws what `render.Renderer` ray casts, with the same camera model (pixel centres, portrait
intrinsics, Habitat's camera looking along -z with y up) and the same `Lighting`: the fragment
shader shades each face two-sided by which side of its plane the camera is on, dims it by the
distance to the camera and truncates to uint8 as the ray caster does. Depth is not read back from
the non-linear depth buffer: the shader writes the camera-frame planar depth as a float into its
own attachment, so it is as exact as the interpolated position (the depth buffer only decides
visibility). Instance ids go to an integer attachment. Rows are drawn top-first (the projection
flips y), so the read-back needs no flip.

The OpenGL context is made lazily on EGL (no display server), once per process and thread that
renders: the first EGL device that gives a context, which is the GPU where its vendor's EGL is
installed and Mesa's llvmpipe on a CPU machine (glvnd lists a GPU vendor's devices before Mesa's
software device, and a device that fails is skipped, so LIBGL_ALWAYS_SOFTWARE is never needed and
never set). Processes never share it: a spawned worker makes its own.

`cast` (arbitrary rays from arbitrary origins, for visibility tests while generating episodes)
is not a rasterisation problem: it goes to an embree scene built on first use.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from softnav.geometry import Intrinsics
from softnav.sim.render import Lighting, Renderer, validate_mesh, validate_request
from softnav.sim.scene_mesh import SceneMesh

NEAR_PLANE = 0.01  # metres; the agent's radius keeps every surface much farther from the camera
_MAX_EGL_DEVICES = 8

_VERTEX_SHADER = """
#version 330
uniform mat4 world_to_clip;
uniform mat4 world_to_camera;
uniform vec3 eye;
in vec3 in_position;
in vec3 in_normal;
in float in_offset;
in vec3 in_shade_front;
in vec3 in_shade_back;
in int in_instance;
out vec3 camera_position;
flat out vec3 shade;
flat out int instance;
void main() {
    vec4 world = vec4(in_position, 1.0);
    camera_position = (world_to_camera * world).xyz;
    // two-sided Lambert: the side of the face's plane the camera is on, one test per face
    shade = dot(in_normal, eye) >= in_offset ? in_shade_front : in_shade_back;
    instance = in_instance;
    gl_Position = world_to_clip * world;
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform float falloff;
uniform float min_depth;
uniform float max_depth;
in vec3 camera_position;
flat in vec3 shade;
flat in int instance;
layout(location = 0) out uvec4 out_rgb;
layout(location = 1) out float out_depth;
layout(location = 2) out int out_instance;
void main() {
    float brightness = 1.0 / (1.0 + falloff * length(camera_position));
    out_rgb = uvec4(min(floor(shade * brightness), vec3(255.0)), 255u);
    out_depth = clamp(-camera_position.z, min_depth, max_depth);
    out_instance = instance;
}
"""


EGL_PACKAGES = "libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri"  # glvnd EGL + GL (both loaded), Mesa EGL, llvmpipe


class GLUnavailableError(RuntimeError):
    """No OpenGL context could be made on EGL in this process; `remedy` says what would help."""

    def __init__(self, reason: str, remedy: str = f"install {EGL_PACKAGES} (Debian/Ubuntu)") -> None:
        super().__init__(reason)
        self.remedy = remedy

    def __reduce__(self):  # keeps `remedy` when it crosses to another process
        return type(self), (str(self), self.remedy)


@dataclass
class _Context:
    """One thread's OpenGL context, its shader program and a framebuffer per image size."""

    ctx: Any  # moderngl.Context
    program: Any  # moderngl.Program
    description: str
    key: tuple[int, int]  # (process id, serial number): what a renderer's GPU buffers belong to
    framebuffers: dict[tuple[int, int], _Targets]


@dataclass
class _Targets:
    rgb: Any  # RGBA8UI texture
    depth: Any  # R32F texture
    instance: Any  # R32I texture
    framebuffer: Any  # all three + a depth buffer
    depth_only: Any  # the depth texture alone, to clear it to max_depth


_LOCAL = threading.local()  # .context: this thread's _Context (an EGL context is current in one thread only)
_SERIAL = itertools.count()
_FAILED: dict[int, GLUnavailableError] = {}  # process id -> why no context could be made (not retried)


def gl_context() -> _Context:
    """This thread's context, made on first use; GLUnavailableError (one line) when none can be.

    Per thread because an EGL context is current in one thread at a time; the main thread of a
    process is the one that renders in this project, so that is one context per process.
    """
    pid = os.getpid()
    context = getattr(_LOCAL, "context", None)
    if context is not None and context.key[0] == pid:  # not one inherited through fork
        return context
    if pid in _FAILED:
        failure = _FAILED[pid]
        raise GLUnavailableError(str(failure), failure.remedy)
    try:
        context = _make_context((pid, next(_SERIAL)))
    except GLUnavailableError as err:
        _FAILED[pid] = err
        raise
    _LOCAL.context = context
    return context


def _make_context(key: tuple[int, int]) -> _Context:
    try:
        import moderngl
    except ImportError as err:
        raise GLUnavailableError(f"moderngl is not installed ({err})", "pip install moderngl") from None
    failures: list[str] = []
    for index in range(_MAX_EGL_DEVICES):
        try:
            ctx = moderngl.create_context(standalone=True, backend="egl", require=330, device_index=index)
        except Exception as err:  # glcontext raises bare Exceptions whose text is the reason
            text = " ".join(str(err).split()) or type(err).__name__
            if "but found" in text:  # no device left to try
                if not failures:
                    failures.append("EGL lists no device")
                break
            failures.append(f"EGL device {index}: {text}")
            continue
        description = f"EGL device {index}: {ctx.info['GL_RENDERER']}, OpenGL {ctx.info['GL_VERSION']}"
        try:
            program = ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
        except Exception as err:  # a driver that cannot compile it is no use either
            failures.append(f"{description}: the shaders do not compile ({' '.join(str(err).split())[:200]})")
            ctx.release()
            continue
        return _Context(ctx, program, description, key, {})
    raise GLUnavailableError("; ".join(failures) or "no EGL device")


def _targets(context: _Context, width: int, height: int) -> _Targets:
    key = (width, height)
    targets = context.framebuffers.get(key)
    if targets is None:
        ctx = context.ctx
        size = (width, height)
        rgb = ctx.texture(size, 4, dtype="u1")
        depth = ctx.texture(size, 1, dtype="f4")
        instance = ctx.texture(size, 1, dtype="i4")
        framebuffer = ctx.framebuffer([rgb, depth, instance], depth_attachment=ctx.depth_renderbuffer(size))
        targets = _Targets(rgb, depth, instance, framebuffer, ctx.framebuffer(color_attachments=[depth]))
        context.framebuffers[key] = targets
    return targets


def _projection(intrinsics: Intrinsics, near: float, far: float) -> np.ndarray:
    """OpenGL projection of the pinhole camera with image row 0 at the top (y flipped)."""
    out = np.zeros((4, 4))
    out[0, 0] = intrinsics.focal / (intrinsics.width / 2.0)
    out[1, 1] = -intrinsics.focal / (intrinsics.height / 2.0)
    out[2, 2] = -(far + near) / (far - near)
    out[2, 3] = -2.0 * far * near / (far - near)
    out[3, 2] = -1.0
    return out


class GLRenderer:
    """Renders a SceneMesh from any camera pose by rasterising it; `render` as `render.Renderer`'s.

    Build once per scene. GPU buffers are made on the first `render`, so a renderer that only
    answers `cast` (episode generation) never touches OpenGL.
    """

    def __init__(self, mesh: SceneMesh, lighting: Lighting | None = None, threads: int | None = None) -> None:
        validate_mesh(mesh)
        self.mesh = mesh
        self.lighting = lighting or Lighting()
        self.threads = threads  # for the embree scene that answers `cast`
        self._vertices = self._vertex_data(mesh, self.lighting)
        lo, hi = mesh.bounds
        self._corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        self._gpu: dict[tuple[int, int], tuple[Any, Any]] = {}  # context key -> (vertex buffer, vertex array)
        self._caster: Renderer | None = None

    @staticmethod
    def _vertex_data(mesh: SceneMesh, lighting: Lighting) -> np.ndarray:
        """One record per triangle corner; every field but the position is the face's."""
        tri = mesh.vertices[mesh.faces].astype(np.float64)
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        offsets = np.einsum("ij,ij->i", normals, tri[:, 0])
        light = np.asarray(lighting.direction, dtype=np.float64)
        lambert = normals @ (light / np.linalg.norm(light))
        albedo = mesh.face_colors.astype(np.float32) / 255.0

        def shade(side: np.ndarray) -> np.ndarray:  # the ray caster's arithmetic (Renderer._face_shade)
            brightness = lighting.ambient + lighting.diffuse * np.maximum(side, 0.0)
            return (albedo * (255.0 * brightness[:, None]) + 0.5).astype(np.float32)

        record = np.dtype(
            [("position", "f4", 3), ("normal", "f4", 3), ("offset", "f4"), ("front", "f4", 3), ("back", "f4", 3),
             ("instance", "i4")]
        )  # fmt: skip
        data = np.empty((len(mesh.faces), 3), record)
        data["position"] = tri
        data["normal"] = normals[:, None]
        data["offset"] = offsets[:, None]
        data["front"] = shade(lambert)[:, None]
        data["back"] = shade(-lambert)[:, None]
        data["instance"] = np.asarray(mesh.face_instance, np.int32)[:, None]
        return data.reshape(-1)

    def _vertex_array(self, context: _Context) -> Any:
        gpu = self._gpu.get(context.key)
        if gpu is None:
            buffer = context.ctx.buffer(self._vertices.tobytes())
            vao = context.ctx.vertex_array(
                context.program,
                [(buffer, "3f 3f 1f 3f 3f 1i", "in_position", "in_normal", "in_offset", "in_shade_front",
                  "in_shade_back", "in_instance")],
            )  # fmt: skip
            gpu = self._gpu[context.key] = (buffer, vao)
        return gpu[1]

    def render(
        self,
        camera_to_world: np.ndarray,
        intrinsics: Intrinsics,
        rgb: bool = True,
        depth: bool = True,
        semantic: bool = True,
        min_depth: float = 0.0,
        max_depth: float = 10.0,
    ) -> dict[str, np.ndarray]:
        """Habitat-keyed observations: `rgb` (H,W,3) uint8, `depth` (H,W,1) float32, `semantic` (H,W) int32.

        Depth is planar (along the optical axis), clipped to [min_depth, max_depth], and max_depth
        where no surface is hit. Semantic is the face's instance id, 0 for structure and misses.
        """
        matrix = validate_request(camera_to_world, intrinsics, rgb, depth, semantic, min_depth, max_depth)
        return self._draw(gl_context(), matrix, intrinsics, rgb, depth, semantic, min_depth, max_depth)

    def _draw(
        self,
        context: _Context,
        matrix: np.ndarray,
        intrinsics: Intrinsics,
        rgb: bool,
        depth: bool,
        semantic: bool,
        min_depth: float,
        max_depth: float,
    ) -> dict[str, np.ndarray]:
        vao = self._vertex_array(context)
        h, w = intrinsics.height, intrinsics.width
        eye = matrix[:3, 3]
        # far plane just beyond the farthest corner of the scene: every surface is drawn (the ray
        # caster sees to infinity) and the depth buffer keeps its precision for the home's size
        far = float(np.sqrt(((self._corners - eye) ** 2).sum(axis=1)).max()) * 1.01 + 1.0
        world_to_camera = np.eye(4)  # the rigid inverse: R^T, -R^T t
        world_to_camera[:3, :3] = matrix[:3, :3].T
        world_to_camera[:3, 3] = -(matrix[:3, :3].T @ eye)
        world_to_clip = _projection(intrinsics, NEAR_PLANE, far) @ world_to_camera
        program = context.program
        program["world_to_clip"].write(world_to_clip.T.astype("f4").tobytes())
        program["world_to_camera"].write(world_to_camera.T.astype("f4").tobytes())
        program["eye"].value = tuple(float(v) for v in eye)
        program["falloff"].value = float(self.lighting.falloff)
        program["min_depth"].value = float(min_depth)
        program["max_depth"].value = float(max_depth)
        targets = _targets(context, w, h)
        ctx = context.ctx
        targets.framebuffer.use()
        targets.framebuffer.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        targets.depth_only.clear(max_depth, 0.0, 0.0, 0.0)  # a pixel that nothing covers: max_depth
        targets.framebuffer.use()
        ctx.enable_only(ctx.DEPTH_TEST)
        vao.render(mode=ctx.TRIANGLES)
        out: dict[str, np.ndarray] = {}
        if rgb:
            out["rgb"] = np.empty((h, w, 3), np.uint8)  # read as RGB: cheaper than slicing RGBA on the CPU
            targets.framebuffer.read_into(out["rgb"], components=3, attachment=0, dtype="u1")
        if depth:
            out["depth"] = np.empty((h, w, 1), np.float32)
            targets.framebuffer.read_into(out["depth"], components=1, attachment=1, dtype="f4")
        if semantic:
            out["semantic"] = np.empty((h, w), np.int32)
            targets.framebuffer.read_into(out["semantic"], components=1, attachment=2, dtype="i4")
        return out

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Instance id (0 for structure or nothing) of the first surface each ray hits (embree)."""
        if self._caster is None:
            self._caster = Renderer(self.mesh, self.lighting, threads=self.threads)
        return self._caster.cast(origins, directions)

    def close(self) -> None:
        """Free this thread's GPU buffers and the embree scene (also done when garbage-collected);
        buffers another thread made stay with that thread's context until it ends."""
        context = getattr(_LOCAL, "context", None)
        gpu = self._gpu.pop(context.key, None) if context is not None else None
        if gpu is not None:
            for item in reversed(gpu):
                item.release()
        self._gpu.clear()
        if self._caster is not None:
            self._caster.close()
            self._caster = None

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # interpreter shutdown: the context may be gone already
            self.close()
