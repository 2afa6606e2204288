"""Run a tiny SFT in a child process and SIGKILL it right after optimizer step `kill_at` (resume tests)."""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import torch
from _train_helpers import make_samples, tiny_sft_config

from softnav.train.sft import train_sft


def main() -> None:
    base, out, kill_at, epochs = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])

    def on_step(step: int) -> None:
        if step == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)

    torch.set_num_threads(1)
    train_sft(make_samples(), out, tiny_sft_config(base, epochs=epochs), on_step=on_step, evaluate=False)


if __name__ == "__main__":
    main()
