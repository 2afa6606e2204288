"""Configuration of SoftNav's SFT trainer and of the tiny preset's base-LM pretraining.

`SFTConfig` defaults are the paper's recipe (§IV-A, docs/architecture.md §5): frozen base LM, projector
lr 1e-4 and LoRA lr 2e-5 in separate AdamW groups, 100 warmup steps then cosine, batch 4 ×
accumulation 4, 6 epochs. It carries the policy's own part configs (LM, LoRA, projector, prompt,
selector), so a trained output directory says everything needed to rebuild the policy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from softnav.policy.config import LMConfig, LoRAConfig, ProjectorConfig, PromptConfig, SelectorConfig, default_projector

# how LoRA layers compute while they train (`train.lora_forward`)
LORA_FORWARDS = ("auto", "adapters", "merged")


@dataclass
class SFTConfig:
    """Supervised fine-tuning of projector + LoRA (+ selector) on teacher decisions."""

    base_lm: str = ""  # directory of the base LM + tokenizer (tiny: train_base_lm's output; paper: lm.path)
    epochs: int = 6
    max_steps: int = 0  # optimizer steps; 0 = run all epochs
    batch_size: int = 4  # samples per micro-batch per process
    grad_accum: int = 4  # micro-batches per optimizer step
    projector_lr: float = 1e-4
    lora_lr: float = 2e-5
    selector_lr: float = 1e-4
    warmup_steps: int = 100  # linear warmup from 0, then cosine decay to min_lr_ratio x lr
    min_lr_ratio: float = 0.0
    weight_decay: float = 0.01
    adam_beta1: float = 0.9
    adam_beta2: float = 0.999
    adam_eps: float = 1e-8
    grad_clip: float = 1.0  # max global gradient norm; 0 = no clipping
    save_every: int = 50  # optimizer steps between checkpoints (and one at the end); 0 = only at the end
    keep_checkpoints: int = 2  # newest checkpoints kept on disk
    val_fraction: float = 0.1  # share of scenes held out for validation
    val_batch_size: int = 8
    val_constrained: bool = False  # decode held-out answers under the coordinate grammar (decision.constrained)
    val_tenths: str = "argmax"  # held-out answers' digit after the point (decision.tenths)
    # train and score on the teacher's frontier decisions only, snapped among frontiers
    # (decision.encoder_stop: the encoder's stop rule takes every decision where the teacher, the same
    # rule on the same encoder, chose an object, so the LM is only ever asked where it explored)
    frontier_targets: bool = False
    # sort each optimizer step's samples by prompt length before cutting them into micro-batches: the
    # step sees the same samples and pads less (Text-Hint's prompts: 26 % padding at 4 x 4, 11 % sorted)
    sort_micro_batches: bool = False
    # how LoRA layers compute their products while training (`train.lora_forward`): "adapters" as
    # PEFT does, "merged" through W + s·B·A (the same function: fewer products where the rank is near
    # the width), "auto" whichever takes fewer multiply-adds, layer by layer
    lora_forward: str = "auto"
    log_every: int = 1  # optimizer steps between metric lines
    progress: bool = True  # tqdm bar
    tensorboard: bool = True  # also log to TensorBoard when it is installed
    mixed_precision: str = "no"  # accelerate's: "no" | "bf16" | "fp16"
    seed: int = 0  # the held-out split, the training subset and everything below unless train_seed says otherwise
    # the optimisation's own seed (initial weights, dropout, batch order); -1: `seed`. A replicate at
    # another train_seed keeps the held-out homes and the training samples, and varies only the run
    train_seed: int = -1
    # projector alignment before SFT (LLaVA stage 1, `train.alignment`): this many single-entity
    # examples from the training decisions; 0 = none (the paper's recipe)
    align_samples: int = 0
    init_from: str = ""  # a policy directory whose projector and LoRA weights SFT starts from
    lm: LMConfig = field(default_factory=LMConfig)  # tiny: only preset and dtype are read, the rest comes from base_lm
    lora: LoRAConfig = field(default_factory=LoRAConfig)
    projector: ProjectorConfig = field(default_factory=default_projector)
    prompt: PromptConfig = field(default_factory=PromptConfig)
    selector: SelectorConfig = field(default_factory=SelectorConfig)

    @property
    def run_seed(self) -> int:
        """The seed of the optimisation: `train_seed`, or `seed` when it is -1."""
        return self.seed if self.train_seed == -1 else self.train_seed

    def validate(self) -> None:
        """Raise ValueError naming the first value out of range."""
        positive = ("epochs", "batch_size", "grad_accum", "val_batch_size", "log_every")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"sft.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("max_steps", "warmup_steps", "save_every", "weight_decay", "grad_clip", "align_samples"):
            if getattr(self, name) < 0:
                raise ValueError(f"sft.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("projector_lr", "lora_lr", "selector_lr"):
            if getattr(self, name) <= 0:
                raise ValueError(f"sft.{name} must be > 0, got {getattr(self, name)}")
        if self.train_seed < -1:
            raise ValueError(f"sft.train_seed must be >= 0, or -1 for sft.seed; got {self.train_seed}")
        if self.keep_checkpoints < 1:
            raise ValueError(f"sft.keep_checkpoints must be >= 1, got {self.keep_checkpoints}")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ValueError(f"sft.min_lr_ratio must be in [0, 1], got {self.min_lr_ratio}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"sft.val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.mixed_precision not in ("no", "bf16", "fp16"):
            raise ValueError(f"sft.mixed_precision must be 'no', 'bf16' or 'fp16', got {self.mixed_precision!r}")
        if self.lora_forward not in LORA_FORWARDS:
            raise ValueError(f"sft.lora_forward must be one of {', '.join(LORA_FORWARDS)}, got {self.lora_forward!r}")
        if self.selector.enabled and self.prompt.interface != "soft":
            raise ValueError(f"the token selector needs the soft interface, not {self.prompt.interface!r}")


@dataclass
class CorpusConfig:
    """How many texts of each kind the base-LM corpus holds (see `teacher.corpus`)."""

    arithmetic: int = 6000  # coordinate-format and spatial-arithmetic sentences (episode frame)
    rooms: int = 1  # room-contents passages per train home
    layouts: int = 4  # described-home passages per train home (a new start pose each)
    questions_per_layout: int = 12


@dataclass
class BaseLMConfig:
    """Pretraining of the tiny preset's base LM with next-token loss on the corpus."""

    lm: LMConfig = field(default_factory=LMConfig)
    corpus: CorpusConfig = field(default_factory=CorpusConfig)
    vocab_size: int = 1024
    seq_len: int = 128
    batch_size: int = 16
    steps: int = 300  # about 5 minutes on two free cores; 2.7 s/step measured on a busy shared machine
    lr: float = 1e-3
    warmup_steps: int = 40
    min_lr_ratio: float = 0.1
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    eval_fraction: float = 0.05  # held-out share of corpus blocks, for the loss before/after
    max_eval_blocks: int = 64  # at most this many held-out blocks are scored (keeps the two evaluations short)
    progress: bool = True
    placeholder_token: str = "<|scene_token|>"  # must match PromptConfig
    delimiter_token: str = "<|coord_end|>"

    def validate(self) -> None:
        for name in ("vocab_size", "seq_len", "batch_size", "steps", "max_eval_blocks"):
            if getattr(self, name) < 1:
                raise ValueError(f"base_lm.{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0:
            raise ValueError(f"base_lm.lr must be > 0, got {self.lr}")
        if not 0.0 < self.eval_fraction < 0.5:
            raise ValueError(f"base_lm.eval_fraction must be in (0, 0.5), got {self.eval_fraction}")
        if self.lm.preset != "tiny":
            raise ValueError(f"base-LM pretraining is for the tiny preset only, not {self.lm.preset!r}")
