"""Limits and settings of `softnav serve` (the `serve` section of a preset)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class ServeConfig:
    """What one server accepts. The bearer token is never configuration: it comes from the
    environment variable named by `token_env` or from `softnav serve --token-file`."""

    host: str = "127.0.0.1"
    port: int = 8765
    token_env: str = "SOFTNAV_SERVE_TOKEN"
    max_sessions: int = 16
    idle_expiry_s: float = 60.0  # a session no request touched for this long is dropped
    max_frame_bytes: int = 16 * 1024 * 1024  # one request body (a 640x480 RGB-D frame is 2.1 MB)
    max_frame_rate_hz: float = 30.0  # per session; a burst of one second's worth is allowed
    max_pixels: int = 1280 * 720  # per frame; the intrinsics at open must fit it
    principal_point_tolerance: float = 0.02  # share of the image size cx, cy may be off centre
    aspect_tolerance: float = 0.01  # relative difference fx, fy may have (square pixels assumed)
