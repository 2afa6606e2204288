"""`softnav reproduce`: the paper's experiments on the embedded benchmark, end to end, resumable.

Stages (each skipped when its output is complete, so a killed run resumes where it stopped):

1. benchmark     homes and OVON-layout episodes of every split
2. encoder       decision lists from the privileged teacher on train homes; the scene encoder
3. base_lm       the tiny preset's base LM on a corpus of train homes (paper preset: skipped)
4. sft_samples   the 3d-policy teacher's decisions in its successful train episodes (with
                 `reproduce.sft_episodes_per_home`, more of them on the same homes than the benchmark holds)
5. variants      SoftNav, Text-Hint + LoRA, SoftNav + selector (K = 32, 96); Text-Hint and Rich-Text are zero-shot
6. eval          every agent on the three validation splits, through one pool of workers
7. tasks         the transfer: GOAT's and SG3D's episodes on the same homes, and SoftNav (trained on
                 OVON alone, zero-shot), the 3d-policy and nearest-frontier on GOAT's three
                 validation splits and SG3D's val (`reproduce.tasks`; `--skip-tasks` leaves it out);
                 with `reproduce.task_encoders`, first each task's own scene encoder (encoder:<task>)
8. report        tables and figures, recomputed from the per-episode result lines

Output layout::

    OUT/encoder/                 decision lists and the trained encoder (encoder/encoder/)
    OUT/encoder-<task>/          a task's own encoder (`reproduce.task_encoders`), laid out likewise
    OUT/base_lm/                 base LM + tokenizer
    OUT/sft_samples/             SFT samples
    OUT/checkpoints/<agent>/     what `softnav eval --checkpoint` reads: encoder/, base_lm/, policy/
    OUT/results/<agent>/<split>.jsonl
    OUT/results/<agent>/<task>-<split>.jsonl   the multi-goal transfer
    OUT/stages.json              seconds per stage (what takes the time)
    OUT/README.md, OUT/*.png     the report
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from softnav._configbase import ConfigError
from softnav.checkpoint_parts import POLICY_DIR
from softnav.evaluate.evaluation import PlannedEval, evaluate_jobs, plan_eval, planned_lines
from softnav.evaluate.variants import ENCODER, FRONTIER, Variant, reproduced_agents, reproduced_trained, variant
from softnav.persistence import write_durable
from softnav.pipeline.layout import ReproductionSetup
from softnav.pipeline.report import write_report
from softnav.sim.benchmark import ensure_benchmark, load_home, scene_ids
from softnav.sim.task import OBJECT_GOAL

SPLITS = OBJECT_GOAL.eval_splits
TASK_AGENTS = ("softnav", "3d-policy", "nearest-frontier")  # the transfer's rows: SoftNav zero-shot and its baselines
TRAJECTORY_FIGURES = 3  # SoftNav episodes on val_unseen drawn on the top-down map


@dataclass
class Reproduction(ReproductionSetup):
    """The stages of one reproduction (module docstring); each is skipped when complete."""

    # checkpoint and benchmark digests of the results headers, each computed once for all plans
    _digests: dict[Any, str] = field(default_factory=dict, repr=False)

    # -- bookkeeping -------------------------------------------------------------------------

    def _stages(self) -> dict[str, Any]:
        path = self.out / "stages.json"
        return json.loads(path.read_text()) if path.exists() else {}

    def _stage(self, name: str, run: Callable[[], Any]) -> None:
        stages = self._stages()
        if stages.get(name, {}).get("complete"):
            self._say(f"[{name}] done already ({stages[name]['seconds']:.0f} s when it ran)")
            return
        self._say(f"[{name}] running")
        began = time.perf_counter()
        detail = run()
        stages = self._stages()
        stages[name] = {"complete": True, "seconds": round(time.perf_counter() - began, 1), "detail": detail}
        write_durable(self.out / "stages.json", json.dumps(stages, indent=2, default=str).encode())
        self._say(f"[{name}] finished in {stages[name]['seconds']:.0f} s")

    def _say(self, text: str) -> None:
        if self.progress:
            print(text, flush=True)

    # -- stages ------------------------------------------------------------------------------

    def check(self) -> None:
        """Refuse what would fail only after minutes of training: counts must be positive."""
        for name, value in (("--episodes", self.episodes), ("--workers", self.workers)):
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ConfigError(f"{name} {value!r}: expected a positive integer")
        if self.out.exists() and not self.out.is_dir():
            raise ConfigError(f"--out {self.out}: is a file; expected a report directory")

    def run(self) -> Path:
        self.check()
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "config.json").write_text(json.dumps(self.cfg.to_dict(), indent=2))
        self._stage("benchmark", self.benchmark)
        self._stage("encoder", self.encoder)
        self._stage("base_lm", self.base_lm)
        self._stage("sft_samples", self.sft)
        for v in reproduced_trained():
            self._stage(f"train:{v.name}", lambda v=v: self.train_variant(v))
        self._stage("eval", self.evaluate)
        if self.cfg.reproduce.tasks:
            if self.cfg.reproduce.task_encoders:
                for task in self.cfg.reproduce.tasks:
                    self._stage(f"encoder:{task}", lambda task=task: self.train_task_encoder(task))
            self._stage("tasks", self.multigoal)
        self._stage("report", lambda: str(write_report(self)))
        return self.out

    def benchmark(self) -> str:
        return str(ensure_benchmark(self.data_dir, self.cfg, progress=self.progress))

    def encoder(self) -> dict[str, Any]:
        from softnav.pipeline.encoder import PIPELINE_NAME, run_encoder_pipeline

        target = self.encoder_run
        if self.reuse_encoder is not None and not target.exists():
            # copied, not linked: the stage may redo a part whose stamp differs, and must not write there
            if not (self.reuse_encoder / PIPELINE_NAME).is_file():
                raise FileNotFoundError(
                    f"--encoder {self.reuse_encoder}: no {PIPELINE_NAME}; expected a `softnav train encoder --out` dir"
                )
            shutil.copytree(self.reuse_encoder, target)

        report = run_encoder_pipeline(
            self.cfg, self.preset, self.overrides, self.data_dir, target,
            zero_shot_splits=OBJECT_GOAL.zero_shot_splits, progress=self.progress,
        )  # fmt: skip
        reused = str(self.reuse_encoder) if self.reuse_encoder is not None else None
        return {"val": report.val_metrics, "zero_shot": report.zero_shot, "reused": reused, "skipped": report.skipped}

    def train_task_encoder(self, task: str) -> dict[str, Any]:
        """The scene encoder trained anew on a task's train split (its sub-tasks' instructions)."""
        from softnav.pipeline.encoder import run_encoder_pipeline

        report = run_encoder_pipeline(
            self.cfg, self.preset, self.overrides, self.data_dir, self.task_encoder(task),
            progress=self.progress, task=task,
        )  # fmt: skip
        return {"val": report.val_metrics, "skipped": report.skipped}

    def base_lm(self) -> dict[str, Any]:
        if self.cfg.lm.preset != "tiny":
            return {"skipped": f"the {self.cfg.lm.preset} preset is pretrained (lm.path)"}
        import torch

        from softnav.train.base_lm import train_base_lm

        torch.set_num_threads(min(2, os.cpu_count() or 1))
        homes = [load_home(self.data_dir, scene) for scene in scene_ids(self.cfg, "train")]
        result = train_base_lm(homes, self.base_lm_dir, self.cfg.base_lm_config(), self.cfg.seed)
        return {"eval_loss_before": result.eval_loss_before, "eval_loss_after": result.eval_loss_after}

    def sft(self) -> dict[str, Any]:
        from softnav.teacher.collect_sft import collect_sft_samples, sft_benchmark

        where = sft_benchmark(self.cfg, self.overrides, self.data_dir, progress=self.progress)
        report = collect_sft_samples(
            where.cfg, self.preset, where.overrides, where.data_dir, self.encoder_dir, self.sft_samples_dir,
            target_samples=self.sft_samples, workers=self.workers, progress=self.progress,
        )  # fmt: skip
        if report.samples == 0:
            raise RuntimeError("the 3d-policy teacher succeeded in no train episode: no SFT samples to train on")
        return {
            "samples": report.samples, "episodes": report.episodes_run, "successful": report.successful_episodes,
            "benchmark": str(where.data_dir),
        }  # fmt: skip

    def _link_parts(self, agent: str) -> Path:
        from softnav.policy.policy import link_parts

        return link_parts(self.checkpoint(agent), self.encoder_dir, self.base_lm_dir)

    def train_variant(self, v: Variant) -> dict[str, Any]:
        import torch

        from softnav.train.alignment import train_with_alignment

        torch.set_num_threads(min(2, os.cpu_count() or 1))
        assert v.interface is not None
        root = self._link_parts(v.name)
        base = str(self.base_lm_dir) if self.cfg.lm.preset == "tiny" else self.cfg.lm.path
        sft = self.cfg.sft_config(v.interface, selector_k=v.selector_k, base_lm_dir=base)
        sft.progress = self.progress
        result, _ = train_with_alignment(self.sft_samples_dir, root / POLICY_DIR, sft)
        return {"steps": result.steps, "last_loss": result.last_loss, "val": result.val}

    def plan(self, agent: str, split: str, task: str = "ovon") -> PlannedEval:
        """One agent on one split, as the report names it; SoftNav's val_unseen run draws trajectories.
        With `reproduce.task_encoders` a multi-goal task's rows read that task's own encoder."""
        family = variant(agent).family
        overrides = list(self.overrides)
        own_encoder = task != "ovon" and self.cfg.reproduce.task_encoders
        encoder = str(self.task_encoder(task) if own_encoder else self.encoder_run)
        if family == ENCODER:
            checkpoint = encoder
        elif family == FRONTIER:
            # the same learned recognition as the 3d-policy, so the rows compare exploration
            checkpoint = encoder
            overrides.append("eval.recogniser=encoder")
        elif not variant(agent).trained:
            checkpoint = str(self._link_parts(agent))
        else:
            checkpoint = str(self.checkpoint(agent))
        if own_encoder and family not in (ENCODER, FRONTIER):  # the OVON policy on the task's encoder
            overrides.append(f"eval.scene_encoder={encoder}")
        from softnav.config import load_config

        cfg = load_config(self.preset, overrides, seed=self.cfg.seed)
        drawn = agent == "softnav" and split == "val_unseen" and task == "ovon"
        episodes = {"ovon": self.episodes, "goat": cfg.reproduce.goat_episodes, "sg3d": cfg.reproduce.sg3d_episodes}
        return plan_eval(
            cfg, self.preset, overrides, self.data_dir, split, agent, episodes[task],
            self.results_file(agent, split, task), self.workers, checkpoint=checkpoint,
            figures_dir=self.out / "trajectories" if drawn else None, n_figures=TRAJECTORY_FIGURES if drawn else 0,
            digests=self._digests, task=task,
        )  # fmt: skip

    def multigoal(self) -> dict[str, Any]:
        """The transfer: each task's episodes on the benchmark's homes, then its rows in one pool."""
        from softnav.sim.multigoal import ensure_task_benchmark
        from softnav.sim.task import task_named

        plans = []
        for task in self.cfg.reproduce.tasks:
            ensure_task_benchmark(self.data_dir, self.cfg, task, progress=self.progress)
            plans += [self.plan(a, s, task) for a in TASK_AGENTS for s in task_named(task).eval_splits]
        reports = evaluate_jobs(plans, self.progress)
        return {
            f"{plan.job.task}:{plan.job.agent}:{plan.job.split}": {
                "episodes": len(planned_lines(plan)),
                "episode_seconds_now": round(report.episode_seconds, 1),
            }
            for plan, report in zip(plans, reports, strict=True)
        }

    def evaluate(self) -> dict[str, Any]:
        """Every agent on every split in one pool, so workers start and load the shared parts once."""
        plans = [self.plan(agent, split) for agent in reproduced_agents() for split in SPLITS]
        reports = evaluate_jobs(plans, self.progress)
        detail: dict[str, Any] = {}
        for plan, report in zip(plans, reports, strict=True):
            lines = planned_lines(plan)
            detail[f"{plan.job.agent}:{plan.job.split}"] = {
                "episodes": len(lines),
                "sr": round(sum(r["success"] for r in lines) / max(len(lines), 1), 4),
                "episode_seconds_now": round(report.episode_seconds, 1),
            }
        return detail
