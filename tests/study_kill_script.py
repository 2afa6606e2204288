"""Run one learning-study point in a child process and SIGKILL it right after optimizer step `kill_at`."""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import torch
from _train_helpers import tiny_sft_config

from softnav.pipeline.learning_study import run_point


def main() -> None:
    base, pool, out, kill_at = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3]), int(sys.argv[4])

    def on_step(step: int) -> None:
        if step == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)

    torch.set_num_threads(1)
    run_point(tiny_sft_config(base, epochs=3), "softnav", pool, None, None, out, 8, on_step=on_step)


if __name__ == "__main__":
    main()
