"""A loopback server for the serve tests: an untrained scene encoder, the micro benchmark, uvicorn on 127.0.0.1."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import threading
import time
from collections.abc import Iterator
from pathlib import Path

from conftest import MICRO_OVERRIDES
from test_encoders_synthetic import SMALL_FEATURES

from softnav.config import Config, load_config
from softnav.encoders.config import SceneEncoderConfig
from softnav.encoders.scene import SceneEncoder
from softnav.encoders.text import TextEncoder
from softnav.serve.config import ServeConfig

TOKEN = "test-token-5f1c9a"  # a recognisable string, so a log line holding it would be found
GEOMETRIC = [*MICRO_OVERRIDES, "perception.segmenter=geometric"]
CATEGORIES = ["chair", "table", "sink", "bed", "lamp", "sofa", "toilet", "couch"]


def small_encoder_checkpoint(directory: Path) -> Path:
    """A checkpoint directory holding a small untrained scene encoder (deterministic decisions)."""
    cfg = SceneEncoderConfig(
        embed_dim=32, num_layers=1, num_heads=2, point_hidden=16, crop_hidden=8, features=SMALL_FEATURES
    )
    model = SceneEncoder(cfg, TextEncoder())
    model.vocabulary = list(CATEGORIES)
    model.save_pretrained(directory / "encoder")
    return directory


def config(overrides: list[str]) -> Config:
    return load_config("micro", overrides, seed=0)


def unthrottled(cfg: Config) -> ServeConfig:
    """The preset's limits without the frame rate cap: the simulator renders faster than a camera."""
    return dataclasses.replace(cfg.serve, max_frame_rate_hz=1e6)


@contextlib.contextmanager
def serving(app: object, access_log: bool = False) -> Iterator[str]:
    """Run `app` with uvicorn on a free loopback port in a thread; yields its URL; stops it on exit.
    `access_log`: uvicorn's access log goes to the root logger (where pytest's caplog reads it)."""
    import uvicorn

    options = {"log_config": None, "access_log": True} if access_log else {"log_level": "warning"}
    if access_log:  # an earlier quiet server configured uvicorn's loggers for the whole process: undo it
        for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
            logger = logging.getLogger(name)
            logger.handlers.clear()
            logger.setLevel(logging.NOTSET)
            logger.propagate = True
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=0, lifespan="on", **options))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("the loopback server did not start within 20 s")
        time.sleep(0.02)
    port = server.servers[0].sockets[0].getsockname()[1]
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=20)
