"""`softnav train encoder`: collect teacher decision lists if needed, train the scene encoder,
optionally measure zero-shot grounding on validation homes. Each stage is skipped when done.

Layout of the output directory::

    decisions/train/         decision lists of `encoder_training.collect_episodes` train episodes
    decisions/<val split>/   (zero-shot stage only) labelled lists on validation homes, never trained on
    encoder/                 the trained encoder (`SceneEncoder.from_pretrained`), train_log.jsonl
    pipeline.json            per stage: what it was made from, seconds taken, its figures

The training stage is redone only when its inputs change (the encoder and training config, the
seed, or the train decision lists); collection resumes episode by episode. It lives in
`pipeline` because it drives the simulator (collection) and the trainer together; `train` itself
reads only the decision-list format.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from softnav.checkpoint_parts import ENCODER_DIR
from softnav.config import Config
from softnav.encoders.scene import WEIGHTS_NAME, SceneEncoder
from softnav.policy.agents import load_frozen_encoder
from softnav.sim.task import OBJECT_GOAL
from softnav.teacher.collect import collect_decision_lists, is_collected
from softnav.teacher.decision_lists import MANIFEST, load_decision_lists, with_episode_frames
from softnav.train.encoder import SUMMARY_NAME, train_encoder, zero_shot_metrics

PIPELINE_NAME = "pipeline.json"
ZERO_SHOT_SPLITS = OBJECT_GOAL.zero_shot_splits
METRICS = ("grounding_top1", "frontier_top1", "decision_acc", "open_vocab_top1")


@dataclass
class PipelineReport:
    """What ran, what was skipped, and the figures (validation accuracies with chance levels)."""

    out_dir: Path
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    val_metrics: dict[str, float] = field(default_factory=dict)
    zero_shot: dict[str, dict[str, float]] = field(default_factory=dict)


def _read_state(out_dir: Path) -> dict[str, Any]:
    path = out_dir / PIPELINE_NAME
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return {}


def _write_state(out_dir: Path, state: dict[str, Any]) -> None:
    tmp = out_dir / (PIPELINE_NAME + ".tmp")
    tmp.write_text(json.dumps(state, indent=1, sort_keys=True))
    tmp.replace(out_dir / PIPELINE_NAME)


def _train_stamp(cfg: Config, decisions: Path) -> str:
    """What the trained encoder depends on: its config, the training config, the seed, the data."""
    manifest = (decisions / MANIFEST).read_bytes()
    text = cfg.digest("scene_encoder", "encoder_training") + f":{cfg.seed}:" + hashlib.sha256(manifest).hexdigest()
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def format_metrics(metrics: dict[str, float], keys: tuple[str, ...] = METRICS) -> list[str]:
    """One line per accuracy: value, chance level, how many it was measured on."""
    lines = []
    for key in keys:
        if key in metrics:
            chance, n = metrics[f"{key}_chance"], int(metrics[f"{key}_n"])
            lines.append(f"{key:22s} {metrics[key]:.3f}  (chance {chance:.3f}, n={n})")
    return lines


def train_episode_count(requested: int, task: str, data_dir: Path) -> int:
    """How many train episodes to collect: `encoder_training.collect_episodes` counts OVON's train
    episodes (every one at the tiny preset); a multi-goal task's train split holds fewer, longer
    episodes, and its task-specific weights are trained on all of them."""
    if task == "ovon":
        return requested
    from softnav.sim.task import task_named

    return min(requested, len(task_named(task).episodes(Path(data_dir), "train")))


def run_encoder_pipeline(
    cfg: Config,
    preset: str,
    overrides: list[str],
    data_dir: Path,
    out_dir: Path,
    zero_shot_splits: tuple[str, ...] = (),
    progress: bool = True,
    task: str = "ovon",
) -> PipelineReport:
    """Collect → train → (zero-shot); returns what ran and the validation figures. With a
    multi-goal `task`, the decisions are that task's (its train split, each sub-task's
    instruction): the task-specific encoder weights the paper trains for GOAT and SG3D."""
    from softnav.sim.benchmark import ensure_benchmark
    from softnav.sim.task import task_named

    tcfg = cfg.encoder_training
    for split in zero_shot_splits:
        if split == "train" or not split.startswith("val"):
            raise ValueError(f"zero-shot split {split!r}: expected a validation split, never train")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ensure_benchmark(data_dir, cfg, progress=progress)
    if task != "ovon":
        from softnav.sim.multigoal import ensure_task_benchmark

        ensure_task_benchmark(data_dir, cfg, task, progress=progress)
    episode_task = task_named(task)
    n_train = train_episode_count(tcfg.collect_episodes, task, data_dir)
    state = _read_state(out_dir)
    report = PipelineReport(out_dir)
    decisions = out_dir / "decisions" / "train"
    encoder_dir = out_dir / ENCODER_DIR

    if is_collected(decisions, "train", data_dir, n_train, task):
        report.skipped.append("collect")
    else:
        start = time.monotonic()
        collect_decision_lists(
            cfg, preset, overrides, data_dir, "train", decisions, n_train,
            strategies=tuple(tcfg.collect_strategies), workers=tcfg.collect_workers, progress=progress, task=task,
        )  # fmt: skip
        report.ran.append("collect")
        report.seconds["collect"] = time.monotonic() - start
        state["collect"] = {"episodes": n_train, "seconds": report.seconds["collect"]}
        _write_state(out_dir, state)

    stamp = _train_stamp(cfg, decisions)
    done = state.get("train", {})
    if done.get("stamp") == stamp and (encoder_dir / WEIGHTS_NAME).is_file():
        report.skipped.append("train")
        report.val_metrics = done.get("val", {})
    else:
        start = time.monotonic()
        train_cfg = dataclasses.replace(tcfg, progress=progress and tcfg.progress)
        # lists collected before the episode frame was recorded get it from the train episodes
        positions = cfg.scene_encoder.episode_position != "none"
        frames = episode_task.episode_frames(data_dir, "train") if positions else None
        report.val_metrics = train_encoder(
            decisions, encoder_dir, train_cfg, cfg.seed, cfg.scene_encoder, frames=frames
        )
        report.ran.append("train")
        report.seconds["train"] = time.monotonic() - start
        state["train"] = {"stamp": stamp, "val": report.val_metrics, "seconds": report.seconds["train"]}
        state.pop("zero_shot", None)  # measured on an older encoder
        _write_state(out_dir, state)

    if zero_shot_splits:
        model: SceneEncoder | None = None
        train_vocab = json.loads((encoder_dir / SUMMARY_NAME).read_text())["train_vocab"]
        stored = state.setdefault("zero_shot", {})
        for split in zero_shot_splits:
            split_dir = out_dir / "decisions" / split
            if split in stored and is_collected(split_dir, split, data_dir, tcfg.zero_shot_episodes, task):
                report.skipped.append(f"zero-shot {split}")
                report.zero_shot[split] = stored[split]
                continue
            start = time.monotonic()
            collect_decision_lists(
                cfg, preset, overrides, data_dir, split, split_dir, tcfg.zero_shot_episodes,
                strategies=tuple(tcfg.collect_strategies), workers=tcfg.collect_workers, progress=progress,
                task=task,
            )  # fmt: skip
            model = model or load_frozen_encoder(encoder_dir)
            records = load_decision_lists(split_dir).records
            if model.episode_positions:
                records = with_episode_frames(records, episode_task.episode_frames(data_dir, split))
            report.zero_shot[split] = zero_shot_metrics(model, records, train_vocab)
            report.ran.append(f"zero-shot {split}")
            report.seconds[f"zero-shot {split}"] = time.monotonic() - start
            stored[split] = report.zero_shot[split]
            _write_state(out_dir, state)
    return report
