"""Skip a test, with the reason, where this process cannot make an OpenGL context on EGL."""

from __future__ import annotations

import pytest

from softnav.sim.render_gl import GLUnavailableError, gl_context


def gl_or_skip() -> None:
    try:
        gl_context()
    except GLUnavailableError as err:
        pytest.skip(f"no OpenGL context on EGL here ({err}); the gl renderer cannot run")
