"""What a reproduction is (its configuration and sizes) and where its outputs lie; the stages
(`pipeline.reproduce`) write there and the report (`pipeline.report`) reads from there."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from softnav.checkpoint_parts import ENCODER_DIR
from softnav.config import Config


@dataclass
class ReproductionSetup:
    cfg: Config
    preset: str
    overrides: list[str]
    data_dir: Path
    out: Path
    episodes: int
    workers: int
    sft_samples: int
    progress: bool = True
    reuse_encoder: Path | None = None  # a `softnav train encoder --out` directory to start the encoder stage from

    @property
    def encoder_run(self) -> Path:
        """The encoder stage's `softnav train encoder --out` directory (what `--checkpoint` takes)."""
        return self.out / "encoder"

    @property
    def encoder_dir(self) -> Path:
        return self.encoder_run / ENCODER_DIR

    @property
    def base_lm_dir(self) -> Path:
        return self.out / "base_lm"

    @property
    def sft_samples_dir(self) -> Path:
        return self.out / "sft_samples"

    def task_encoder(self, task: str) -> Path:
        """A multi-goal task's own scene encoder (`reproduce.task_encoders`), a `train encoder --task` dir."""
        return self.out / f"encoder-{task}"

    def checkpoint(self, agent: str) -> Path:
        return self.out / "checkpoints" / agent

    def results_file(self, agent: str, split: str, task: str = "ovon") -> Path:
        """OVON's `results/<agent>/<split>.jsonl`; a multi-goal task's `results/<agent>/<task>-<split>.jsonl`."""
        name = split if task == "ovon" else f"{task}-{split}"
        return self.out / "results" / agent / f"{name}.jsonl"
