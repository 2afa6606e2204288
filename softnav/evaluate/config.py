"""Configuration of evaluation runs."""

from __future__ import annotations

from dataclasses import dataclass

IMAGE_GOAL_INPUTS = ("category", "visual")


@dataclass
class EvalConfig:
    """Defaults of `softnav eval`; every one can be overridden on the command line."""

    episodes_per_split: int = 120  # the paper's protocol
    workers: int = 2
    backend: str = "process"  # where episodes run: "process" (a pool on this machine) | "ray" (pip install -e ".[ray]")
    ray_address: str = ""  # backend "ray": a running cluster's address; empty = a local Ray with `workers` CPUs
    recogniser: str = "ground-truth"  # frontier baselines: "ground-truth" (privileged) | "encoder" (--checkpoint)
    recogniser_threshold: float = 0.5  # least grounding probability of a goal (encoder recogniser, 3d-policy)
    # least open-vocabulary probability that the goal is the instruction's name, against every training
    # name (encoder recogniser, 3d-policy); 0 = no naming gate: chosen on held-out train homes (docs/deviations.md §5)
    naming_threshold: float = 0.0
    # encoder recogniser, 3d-policy: no frontier left and no object passes the stop rule → "best-object"
    # (go to the object the rule scores best and stop there) | "rescue" (the paper's; docs/deviations.md §17)
    exhausted: str = "best-object"
    # encoder recogniser, 3d-policy, SoftNav's encoder stop: with this many steps or fewer left in the
    # budget and no object accepted, take the `exhausted` choice although frontiers are left (an
    # episode that would time out gets one try); 0 = off (docs/deviations.md §17)
    reserve_steps: int = 0
    # 3d-policy: frontier score = frontier-head logit - this x metres to the frontier; 0 = MTU3D's argmax
    # (chosen on held-out train homes: docs/deviations.md §5)
    frontier_distance_weight: float = 0.0
    # random- and best-frontier: choose only among the frontiers SoftNav's answer may snap to (the
    # paper's guardrail, decision.ratio and decision.ratio_floor), so that they bound SoftNav's choice
    frontier_guardrail: bool = False
    # an episode whose stored geodesic differs from the one recomputed on its home by more than
    # this (metres) is refused before the run: its start or goals moved since it was written
    geodesic_tolerance: float = 0.05
    # how an encoder agent reads a GOAT image goal: "category" (its name, as MTU3D runs GOAT) | "visual"
    # (the image alone, through the visual backbone and the checkpoint's image-goal map, encoders/image_goal.py)
    image_goals: str = "category"
    # SoftNav-family agents: the scene encoder to read instead of the checkpoint's own encoder/ (a
    # `softnav train encoder --out DIR`, e.g. `--task goat`'s task-specific weights, as the paper runs
    # GOAT and SG3D); the projector, LoRA and LM stay the checkpoint's. Empty = the checkpoint's encoder
    scene_encoder: str = ""


@dataclass
class ReproduceConfig:
    """`softnav reproduce`: how much SFT data to distil (the paper: ~1,200 samples)."""

    # the SFT teacher stops at this many samples; 0 = no cap: every decision of its successful train episodes
    sft_samples: int = 1200
    # train episodes per home that the SFT teacher plays; 0 = the benchmark's own (`dataset.episodes_per_home`).
    # More: a benchmark generated beside the default one, on the same homes, whose first
    # `dataset.episodes_per_home` episodes per home are the benchmark's own (`teacher.collect_sft.sft_benchmark`)
    sft_episodes_per_home: int = 0
    # the multi-goal transfer (GOAT, SG3D): tasks run after the OVON evaluation, and episodes per split
    tasks: tuple[str, ...] = ("goat", "sg3d")
    goat_episodes: int = 30
    sg3d_episodes: int = 100
    # the scene encoder of each task's rows: False = the OVON encoder (zero-shot); True = trained anew
    # on the task's train split (the paper's task-specific weights, as MTU3D trains PQ3D's), read by
    # the 3d-policy and nearest-frontier as their checkpoint and by SoftNav under its OVON projector,
    # LoRA and LM (`eval.scene_encoder`); about an hour per task at the tiny preset on two cores
    task_encoders: bool = False
    # whose successful decisions are distilled: "3d-policy" (the paper) | "privileged" (smoke tests) |
    # "best-eligible-frontier" (privileged frontier targets within SoftNav's guardrail; teacher/collect_sft.py)
    sft_teacher: str = "3d-policy"
