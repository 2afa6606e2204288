"""SoftNav SFT: train the projector and LoRA (and the optional token selector) on teacher decisions.

The loop, in one sitting (nanoGPT-style): the base LM is frozen and wrapped with LoRA; the
trainable parts form three AdamW groups (projector 1e-4, LoRA 2e-5, selector) under one
schedule (linear warmup, then cosine). Each optimizer step accumulates `grad_accum` micro-batches
of `batch_size` samples taken in a seeded per-epoch permutation (with `sort_micro_batches`, each
step's samples sorted by prompt length before the cut), clips the global gradient norm,
steps, and logs one JSON line (step, loss, lr per group, token accuracy). LoRA layers compute
their products as `sft.lora_forward` says (`train.lora_forward`: through the merged weight where
that takes fewer multiply-adds, the tiny preset's full rank). Everything runs through
`accelerate.Accelerator`, so the same code runs on several GPUs (each process takes its slice of
a micro-batch) or on the CPU.

Checkpoints resume exactly (bit-for-bit on CPU): `checkpoints/step-NNNNNN/` holds the policy as
`SoftNavPolicy.from_pretrained` reads it (projector safetensors, PEFT LoRA adapter, selector safetensors, tokenizer,
config), the optimizer (tensors in safetensors, the rest in JSON), the scheduler (JSON), the
python/numpy/torch RNG states and the data position (epoch, micro-batch within it). No pickle.
A checkpoint is written to a ``.tmp`` directory and renamed, so a kill leaves either the whole
checkpoint or none; on resume the newest whole one is used and stray ``.tmp`` ones are removed.

At the end the held-out scenes are scored (teacher-forced loss and token accuracy; greedy
decoding's coordinate error, parse rate, and how often the entity nearest the answer is the
teacher's), once under free decoding and once under the coordinate grammar, and the policy is
written to ``final/``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import random
import shutil
import time
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from accelerate import Accelerator
from peft import set_peft_model_state_dict
from safetensors.torch import load_file
from safetensors.torch import save as save_tensors
from torch import nn
from tqdm import tqdm
from transformers import PreTrainedTokenizerBase

from softnav._configbase import ConfigError, from_dict, to_dict
from softnav.geometry import CoordinateParseError, parse_coordinate
from softnav.persistence import read_json, write_durable, write_json
from softnav.policy.config import DecisionConfig
from softnav.policy.policy import POLICY_CONFIG, SELECTOR_WEIGHTS, PolicyConfig, SoftNavPolicy, load_base_lm
from softnav.teacher.sft_samples import SFTSample, load_sft_samples
from softnav.train.answer_places import loss_by_place
from softnav.train.config import SFTConfig
from softnav.train.data import (
    InstructionEncoder,
    SFTCollator,
    epoch_order,
    lm_decisions,
    prompt_lengths,
    sorted_within_steps,
)
from softnav.train.holdout import split_by_scene
from softnav.train.lora_forward import use_lora_forward
from softnav.types import FRONTIER

METRICS_NAME = "metrics.jsonl"
EVAL_NAME = "eval.json"
TRAINER_STATE = "trainer_state.json"
# Config keys a resumed run may change: they do not alter the numbers already computed.
RESUMABLE_KEYS = (
    "max_steps",
    "progress",
    "tensorboard",
    "save_every",
    "keep_checkpoints",
    "log_every",
    "val_batch_size",
    "val_tenths",  # the held-out answers are decoded once training has ended
)


# --------------------------------------------------------------------------- small pieces


def warmup_cosine(step: int, warmup: int, total: int, min_ratio: float = 0.0) -> float:
    """LR multiplier: linear from 0 to 1 over `warmup` steps, then cosine down to `min_ratio` at `total`."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    span = max(1, total - warmup)
    progress = min(1.0, (step - warmup) / span)
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


# --------------------------------------------------------------------------- building the policy


def build_policy(cfg: SFTConfig, samples: Sequence[SFTSample]) -> tuple[SoftNavPolicy, PreTrainedTokenizerBase]:
    """The trainable policy for these samples: frozen base LM + LoRA, projector, selector, and the
    collator that turns samples into its batches."""
    if not samples:
        raise ValueError("cannot build a policy for an empty sample set")
    lm, tokenizer = load_base_lm(cfg.lm, cfg.base_lm)
    encoder = _instruction_encoder(cfg, samples)
    entity_dim = int(np.asarray(samples[0].scene.embeddings).shape[1])
    collator = SFTCollator(tokenizer, cfg.prompt, instruction_encoder=encoder)
    policy = SoftNavPolicy.build(
        PolicyConfig.of(cfg), lm, tokenizer, entity_dim=entity_dim,
        instruction_dim=_instruction_dim(samples, encoder), recipe=to_dict(cfg), batcher=collator,
    )  # fmt: skip
    return policy, tokenizer


def parameter_groups(module: SoftNavPolicy, cfg: SFTConfig) -> list[dict[str, Any]]:
    """AdamW groups by part, each split into decayed matrices and undecayed vectors (biases, norms)."""
    parts = [("lora", module.lm, cfg.lora_lr), ("projector", module.projector, cfg.projector_lr)]
    parts.append(("selector", module.selector, cfg.selector_lr))
    groups = []
    for name, part, lr in parts:
        if part is None:
            continue
        params = [p for p in part.parameters() if p.requires_grad]
        decay = [p for p in params if p.ndim >= 2]
        flat = [p for p in params if p.ndim < 2]
        if decay:
            groups.append({"params": decay, "lr": lr, "weight_decay": cfg.weight_decay, "name": name})
        if flat:
            groups.append({"params": flat, "lr": lr, "weight_decay": 0.0, "name": f"{name}_no_decay"})
    return groups


# --------------------------------------------------------------------------- checkpoints


def _load_config(directory: Path) -> SFTConfig:
    recipe = SoftNavPolicy.read_recipe(directory)
    recipe.setdefault("lora_forward", "adapters")  # every run before the setting trained PEFT's adapters
    try:
        return from_dict(SFTConfig, recipe, f"{directory / POLICY_CONFIG}")
    except ConfigError as err:
        raise ValueError(str(err)) from None


def _optimizer_files(optimizer: torch.optim.Optimizer) -> tuple[bytes, dict[str, Any]]:
    state = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for index, entry in state["state"].items():
        for key, value in entry.items():
            if isinstance(value, torch.Tensor):
                tensors[f"{index}.{key}"] = value.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(index), {})[key] = value
    return save_tensors(tensors), {"param_groups": state["param_groups"], "scalars": scalars}


def _load_optimizer(optimizer: torch.optim.Optimizer, directory: Path) -> None:
    tensors = load_file(str(directory / "optimizer.safetensors"))
    meta = read_json(directory / "optimizer.json")
    state: dict[int, dict[str, Any]] = {}
    for name, tensor in tensors.items():
        index, key = name.split(".", 1)
        state.setdefault(int(index), {})[key] = tensor
    for index, entries in meta["scalars"].items():
        state.setdefault(int(index), {}).update(entries)
    groups = meta["param_groups"]
    for group in groups:
        if "betas" in group:
            group["betas"] = tuple(group["betas"])
    optimizer.load_state_dict({"state": state, "param_groups": groups})


def _rng_state() -> tuple[bytes, dict[str, Any]]:
    tensors = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"cuda{i}"] = s
    version, keys, pos, has_gauss, gauss = np.random.get_state()
    py_version, py_state, py_gauss = random.getstate()
    meta = {
        "numpy": {"version": version, "keys": keys.tolist(), "pos": pos, "has_gauss": has_gauss, "gauss": gauss},
        "python": {"version": py_version, "state": list(py_state), "gauss": py_gauss},
    }
    return save_tensors(tensors), meta


def _set_rng_state(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    torch.set_rng_state(tensors["torch"])
    if torch.cuda.is_available():
        cuda = [tensors[k] for k in sorted(tensors) if k.startswith("cuda")]
        if cuda:
            torch.cuda.set_rng_state_all(cuda)
    n = meta["numpy"]
    np.random.set_state((n["version"], np.asarray(n["keys"], dtype=np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    p = meta["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss"]))


@dataclass
class Position:
    """Where training stands: optimizer steps done, and the next micro-batch (epoch, index in it)."""

    step: int = 0
    epoch: int = 0
    micro: int = 0


def _checkpoint_dirs(out_dir: Path) -> list[Path]:
    root = out_dir / "checkpoints"
    if not root.is_dir():
        return []
    return sorted(
        p for p in root.iterdir() if p.is_dir() and p.name.startswith("step-") and not p.name.endswith(".tmp")
    )


def save_checkpoint(
    out_dir: Path,
    module: SoftNavPolicy,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LambdaLR,
    position: Position,
    cfg: SFTConfig,
    data_digest: str,
) -> Path:
    """Write everything an exact resume needs into a temporary directory, then rename it into place."""
    root = out_dir / "checkpoints"
    final = root / f"step-{position.step:06d}"
    tmp = root / f"{final.name}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    module.save_pretrained(tmp)
    opt_bytes, opt_meta = _optimizer_files(optimizer)
    write_durable(tmp / "optimizer.safetensors", opt_bytes)
    write_json(tmp / "optimizer.json", opt_meta)
    write_json(tmp / "scheduler.json", scheduler.state_dict())
    rng_bytes, rng_meta = _rng_state()
    write_durable(tmp / "rng.safetensors", rng_bytes)
    state = {"position": dataclasses.asdict(position), "rng": rng_meta, "data_digest": data_digest}
    write_json(tmp / TRAINER_STATE, state)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    for old in _checkpoint_dirs(out_dir)[: -cfg.keep_checkpoints]:
        shutil.rmtree(old)
    return final


def with_absolute_base_lm(cfg: SFTConfig) -> SFTConfig:
    """`cfg` with its base-LM directory made absolute (a relative one is relative to the working
    directory, as `load_base_lm` reads it), so the recipe a policy stores does not depend on it."""
    if not cfg.base_lm or Path(cfg.base_lm).is_absolute():
        return cfg
    return dataclasses.replace(cfg, base_lm=str(Path(cfg.base_lm).absolute()))


def _compatible(saved: SFTConfig, cfg: SFTConfig, where: Path) -> None:
    # a checkpoint written before base-LM paths were stored absolute holds it relative to the working directory
    a, b = to_dict(with_absolute_base_lm(saved)), to_dict(cfg)
    for key in RESUMABLE_KEYS:
        a.pop(key, None)
        b.pop(key, None)
    differ = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    if differ:
        raise ValueError(f"{where} was written with a different config (keys {differ}); resume with the same config")


def load_weights(module: SoftNavPolicy, directory: Path) -> None:
    """The LoRA adapter and projector of a policy or checkpoint directory, into `module`."""
    path = directory / "lora" / "adapter_model.safetensors"
    if not path.is_file():
        raise FileNotFoundError(f"{directory}: no lora/adapter_model.safetensors; expected a policy directory")
    result = set_peft_model_state_dict(module.lm, load_file(str(path)))
    if getattr(result, "unexpected_keys", None):
        raise ValueError(f"{directory / 'lora'}: unexpected LoRA keys {result.unexpected_keys[:4]}")
    missing_lora = [k for k in getattr(result, "missing_keys", []) if "lora_" in k]
    if missing_lora:
        raise ValueError(f"{directory / 'lora'}: LoRA weights missing for {missing_lora[:4]}")
    if module.projector is not None:
        module.projector.load_state_dict(load_file(str(directory / "projector" / "projector.safetensors")))


def load_checkpoint(
    directory: Path,
    module: SoftNavPolicy,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LambdaLR,
    cfg: SFTConfig,
    data_digest: str,
) -> Position:
    """Restore weights, optimizer, scheduler and RNG from a checkpoint; return its data position."""
    _compatible(_load_config(directory), cfg, directory)
    state = read_json(directory / TRAINER_STATE)
    if state["data_digest"] != data_digest:
        raise ValueError(
            f"{directory} was trained on different samples (digest {state['data_digest']}); resume needs the same"
        )
    load_weights(module, directory)
    if module.selector is not None:
        module.selector.load_state_dict(load_file(str(directory / "selector" / SELECTOR_WEIGHTS)))
    _load_optimizer(optimizer, directory)
    scheduler.load_state_dict(read_json(directory / "scheduler.json"))
    _set_rng_state(load_file(str(directory / "rng.safetensors")), state["rng"])
    return Position(**state["position"])


# --------------------------------------------------------------------------- evaluation


@torch.no_grad()
def teacher_forced_scores(module: SoftNavPolicy, samples: Sequence[SFTSample], batch_size: int) -> dict[str, Any]:
    """The held-out scores that do not depend on decoding: teacher-forced loss, token accuracy and
    the loss by place in the answer (`train.answer_places`)."""
    was_training = module.training
    module.eval()
    loss_sum = tokens = correct = 0.0
    for start in range(0, len(samples), batch_size):
        loss, ok, n = module(list(samples[start : start + batch_size]))
        loss_sum, correct, tokens = loss_sum + float(loss) * float(n), correct + float(ok), tokens + float(n)
    by_place = loss_by_place(module, samples, batch_size)
    module.train(was_training)
    tokens = max(tokens, 1.0)
    return {"loss": loss_sum / tokens, "token_accuracy": correct / tokens, "loss_by_place": by_place}


@torch.no_grad()
def evaluate_policy(
    module: SoftNavPolicy,
    samples: Sequence[SFTSample],
    batch_size: int,
    max_new_tokens: int = 16,
    constrained: bool = False,
    integer_digits: int = DecisionConfig.integer_digits,
    records: list[dict[str, Any]] | None = None,
    teacher_forced: dict[str, Any] | None = None,
    frontiers_only: bool = False,
    tenths: str = DecisionConfig.tenths,
    progress: str = "",
) -> dict[str, Any]:
    """Held-out scores: the teacher-forced ones (`teacher_forced_scores`, computed here unless given:
    they are the same under either decoding); greedy answers' coordinate error (metres, episode
    frame), parse rate, and the share whose nearest entity is the teacher's target. `constrained`
    decodes under the coordinate grammar, as the agent does with `decision.constrained` (and
    `decision.integer_digits`). `records`, when given, gets one line per decision (its answer and
    whether it snapped to the teacher's target), for paired comparisons of two policies on the same
    decisions. `frontiers_only` snaps answers among a decision's frontiers only (`sft.frontier_targets`,
    as the agent snaps them without `decision.snap_to_objects`). `tenths`: how the digit after each
    point is chosen (`decision.tenths`). `progress`, when not empty, labels a progress bar of the
    decisions decoded (hundreds of held-out decisions take minutes on a CPU)."""
    if not samples:
        return {"n": 0}
    forced = teacher_forced if teacher_forced is not None else teacher_forced_scores(module, samples, batch_size)
    was_training = module.training
    module.eval()
    collator = module.batcher
    if not isinstance(collator, SFTCollator):
        raise TypeError("evaluate_policy needs a policy built by build_policy (its batcher is an SFTCollator)")
    prompt = SFTCollator(collator.tokenizer, collator.cfg, padding_side="left", with_target=False,
                         instruction_encoder=collator.instruction_encoder)  # fmt: skip
    errors: list[float] = []
    snap_gaps: list[float] = []  # how far each answer is from the entity it snaps to
    parsed = matched = with_target = in_top3 = with_scores = same_kind = 0
    bar = tqdm(total=len(samples), desc=progress, unit="decision", disable=not progress, leave=False)
    for start in range(0, len(samples), batch_size):
        chunk = list(samples[start : start + batch_size])
        batch = prompt(chunk, module.selector).to(module.lm.device)
        gen = module.generate(module.embed(batch), batch.attention_mask, max_new_tokens=max_new_tokens,
                              constrained=constrained, integer_digits=integer_digits, tenths=tenths)  # fmt: skip
        for sample, text in zip(chunk, gen.texts, strict=True):
            line: dict[str, Any] = {"episode_id": f"{sample.episode_id}@{sample.step}", "answer": text,
                                    "success": False, "in_teacher_top3": 0.0}  # fmt: skip
            if records is not None:
                records.append(line)
            try:
                xy = np.asarray(parse_coordinate(text))
            except CoordinateParseError:
                continue
            parsed += 1
            errors.append(float(np.linalg.norm(xy - np.asarray(sample.target_xy))))
            line["error"] = errors[-1]  # metres from the teacher's target
            if sample.target_index >= 0 and len(sample.scene.kinds):
                entity_xy = sample.frame.to_episode(np.asarray(sample.scene.positions)).reshape(-1, 2)
                with_target += 1
                gaps = np.linalg.norm(entity_xy - xy, axis=1)
                if frontiers_only:
                    gaps[np.asarray(sample.scene.kinds) != FRONTIER] = np.inf
                snapped = int(np.argmin(gaps))
                snap_gaps.append(float(gaps[snapped]))
                matched += int(snapped == sample.target_index)
                line.update(success=snapped == sample.target_index, snapped=snapped, target=sample.target_index)
                same_kind += int(sample.scene.kinds[snapped] == sample.target_kind)
                if sample.scene.scores is not None:  # the teacher's own head scores
                    with_scores += 1
                    top3 = snapped in np.argsort(-np.asarray(sample.scene.scores), kind="stable")[:3]
                    in_top3 += int(top3)
                    line["in_teacher_top3"] = float(top3)
        bar.update(len(chunk))  # after the chunk is decoded, so the bar counts work done
    bar.close()
    module.train(was_training)
    nan = None  # JSON has no NaN: a score with nothing to average is null
    return {
        "n": len(samples),
        "loss": forced["loss"],
        "token_accuracy": forced["token_accuracy"],
        "parse_rate": parsed / len(samples),
        "coordinate_error_mean": float(np.mean(errors)) if errors else nan,
        "coordinate_error_median": float(np.median(errors)) if errors else nan,
        "nearest_entity_is_target": matched / with_target if with_target else nan,
        # a looser reading of the same answers: the snapped entity is of the teacher's target's kind,
        # or among the three entities the teacher's heads scored highest
        "nearest_entity_kind_is_target_kind": same_kind / with_target if with_target else nan,
        "nearest_entity_in_teacher_top3": in_top3 / with_scores if with_scores else nan,
        # small: the answer copies some entity's coordinate; large: it writes a place between them
        "snap_distance_median": float(np.median(snap_gaps)) if snap_gaps else nan,
        # teacher-forced loss per place of the answer (sign, tens, units, tenths, format): which
        # digits the LM reads (`train.answer_places`)
        "loss_by_place": forced["loss_by_place"],
    }


FREE, GRAMMAR = "free", "grammar"  # the two ways held-out answers are decoded


def decisions_name(decoding: str) -> str:
    """The file of a final policy's held-out decisions under `decoding`, one per line."""
    return f"val_decisions-{decoding}.jsonl"


def score_both_decodings(
    module: SoftNavPolicy,
    samples: Sequence[SFTSample],
    batch_size: int,
    records: dict[str, list[dict[str, Any]]] | None = None,
    frontiers_only: bool = False,
    tenths: str = DecisionConfig.tenths,
    progress: bool = False,
) -> dict[str, dict[str, float | None]]:
    """Held-out scores under free greedy decoding and under the coordinate grammar: the first says
    whether the LM writes the answer format itself, the second what the agent gets with
    `decision.constrained`. Both choose the digit after each point by `tenths`."""
    lines = {} if records is None else records
    forced = teacher_forced_scores(module, samples, batch_size) if samples else None
    return {
        decoding: evaluate_policy(
            module,
            samples,
            batch_size,
            constrained=decoding == GRAMMAR,
            records=lines.setdefault(decoding, []),
            teacher_forced=forced,
            frontiers_only=frontiers_only,
            tenths=tenths,
            progress=f"held-out decisions, {decoding}" if progress else "",
        )
        for decoding in (FREE, GRAMMAR)
    }


# --------------------------------------------------------------------------- training


@dataclass
class SFTResult:
    out_dir: Path
    final_dir: Path
    steps: int
    last_loss: float
    val: dict[str, Any]
    seconds: float


def data_digest(samples: Sequence[SFTSample]) -> str:
    """A short hash of which samples, in which order, a run trains on."""
    keys = [f"{s.episode_id}/{s.step}/{s.target_label}" for s in samples]
    return hashlib.sha256("\n".join(keys).encode()).hexdigest()[:16]


def _instruction_encoder(cfg: SFTConfig, samples: Sequence[SFTSample]) -> InstructionEncoder | None:
    if not cfg.selector.enabled or all(s.instruction_embedding is not None for s in samples):
        return None
    from softnav.encoders.text import TextEncoder

    return TextEncoder().encode


def _instruction_dim(samples: Sequence[SFTSample], encoder: InstructionEncoder | None) -> int | None:
    for s in samples:
        if s.instruction_embedding is not None:
            return len(s.instruction_embedding)
    return None if encoder is None or not samples else int(encoder([samples[0].instruction]).shape[-1])


def _step_of(line: str) -> int | None:
    """The step of a metrics line, or None for a line cut short by a kill."""
    try:
        return int(json.loads(line)["step"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError):
        return None


class _MetricLog:
    """JSON lines (and TensorBoard when installed); a resumed run drops lines past its checkpoint."""

    def __init__(self, out_dir: Path, resume_step: int, tensorboard: bool, enabled: bool) -> None:
        self.path = out_dir / METRICS_NAME
        self.enabled = enabled
        self.tb = None
        if not enabled:
            return
        if self.path.exists():
            lines = self.path.read_text().splitlines()
            kept = [ln for ln in lines if (step := _step_of(ln)) is not None and step <= resume_step]
            self.path.write_text("".join(f"{ln}\n" for ln in kept))
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                pass
            else:
                self.tb = SummaryWriter(str(out_dir / "tensorboard"))

    def write(self, record: dict[str, Any]) -> None:
        if not self.enabled:
            return
        with open(self.path, "a") as fh:
            fh.write(json.dumps(record, sort_keys=True) + "\n")
        if self.tb is not None:
            for key, value in record.items():
                if isinstance(value, (int, float)) and key != "step":
                    self.tb.add_scalar(f"train/{key}", value, record["step"])
            for key, value in record.get("lr", {}).items():
                self.tb.add_scalar(f"lr/{key}", value, record["step"])

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


@dataclass
class StepStats:
    loss: float  # mean of the micro-batches' token-mean losses
    token_accuracy: float  # argmax = label over every label token of the step
    lrs: dict[str, float]  # the lr each parameter group stepped with
    grad_norm: float  # global gradient norm before clipping: where a loss spike came from


def train_step(
    accelerator: Accelerator,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    micro_batches: Sequence[Sequence[SFTSample]],
    grad_clip: float,
) -> StepStats:
    """One optimizer step over accumulated micro-batches (gradients sync only on the last one)."""
    loss_sum = correct = tokens = 0.0
    for j, samples in enumerate(micro_batches):
        sync = j == len(micro_batches) - 1
        with accelerator.autocast(), accelerator.no_sync(model) if not sync else nullcontext():
            loss, ok, n = model(samples)
            accelerator.backward(loss / len(micro_batches))
        loss_sum, correct, tokens = loss_sum + float(loss.detach()), correct + float(ok), tokens + float(n)
    # an infinite bound measures the norm and scales nothing (some engines, e.g. DeepSpeed, return None)
    norm = accelerator.clip_grad_norm_(model.parameters(), grad_clip if grad_clip > 0 else math.inf)
    lrs = {g.get("name", str(i)): float(g["lr"]) for i, g in enumerate(optimizer.param_groups)}
    optimizer.step()
    scheduler.step()
    optimizer.zero_grad(set_to_none=True)
    grad_norm = math.nan if norm is None else float(norm)
    return StepStats(loss_sum / len(micro_batches), correct / max(tokens, 1.0), lrs, grad_norm)


def _accelerator(mixed_precision: str) -> Accelerator:
    """accelerate keeps one state per process and refuses another precision once it is set, so a
    process that trains at fp32 and then at bf16 (the test suite, a notebook) resets it first.
    The processes of one distributed run all train at the same precision and never reset."""
    from accelerate.state import AcceleratorState

    if AcceleratorState._shared_state.get("_mixed_precision", mixed_precision) != mixed_precision:
        AcceleratorState._reset_state()
    return Accelerator(mixed_precision=mixed_precision, cpu=not torch.cuda.is_available())


def train_sft(
    samples: str | Path | Sequence[SFTSample],
    out_dir: str | Path,
    cfg: SFTConfig,
    *,
    resume: bool = True,
    on_step: Callable[[int], None] | None = None,
    evaluate: bool = True,
    held_out: Sequence[SFTSample] | None = None,
    score_training: int = 0,
) -> SFTResult:
    """Train the policy on SFT samples (a directory or a list) into `out_dir` (see the module docstring).

    `resume` continues from the newest checkpoint in `out_dir`; `on_step(step)` is called after each
    optimizer step (and its checkpoint, if one was due); `evaluate=False` skips the held-out scoring.
    `held_out` gives the held-out samples instead of `sft.val_fraction`'s split (then every sample of
    `samples` trains): the learning study scores runs of different sizes on the same homes.
    `score_training` > 0 also scores that many training samples (a seeded draw) under free decoding,
    written to eval.json as `train_free`: whether the LM fits the decisions it was trained on.
    """
    cfg.validate()
    cfg = with_absolute_base_lm(cfg)  # the recipe then finds its base LM from any working directory
    t0 = time.perf_counter()
    out = Path(out_dir)
    all_samples = load_sft_samples(samples) if isinstance(samples, (str, Path)) else list(samples)
    if held_out is None:
        train, val = split_by_scene(all_samples, cfg.val_fraction, cfg.seed)
    else:
        val = list(held_out)
        shared = {s.scene_id for s in val} & {s.scene_id for s in all_samples}
        if shared:
            raise ValueError(f"held-out samples share homes with the training samples: {sorted(shared)[:4]}")
        train = all_samples
    train, val = lm_decisions(train, cfg.frontier_targets), lm_decisions(val, cfg.frontier_targets)
    if not train:
        raise ValueError(
            "no training samples: the sample set is empty (or every scene went to validation, or with"
            " decision.encoder_stop no sample has a frontier target)"
        )
    digest = data_digest(train)

    accelerator = _accelerator(cfg.mixed_precision)
    torch.manual_seed(cfg.run_seed)
    np.random.seed(cfg.run_seed)
    random.seed(cfg.run_seed)
    module, _ = build_policy(cfg, all_samples)
    if cfg.init_from:
        load_weights(module, Path(cfg.init_from))
    module = module.to(accelerator.device)
    module.train()
    use_lora_forward(module.lm, cfg.lora_forward)

    world, rank = accelerator.num_processes, accelerator.process_index
    per_micro = cfg.batch_size * world
    n_micro = math.ceil(len(train) / per_micro)
    steps_per_epoch = math.ceil(n_micro / cfg.grad_accum)
    total = cfg.epochs * steps_per_epoch
    if cfg.max_steps:
        total = min(total, cfg.max_steps)
    schedule_total = cfg.epochs * steps_per_epoch  # the cosine spans the whole run even when max_steps cuts it

    optimizer = torch.optim.AdamW(
        parameter_groups(module, cfg), betas=(cfg.adam_beta1, cfg.adam_beta2), eps=cfg.adam_eps, foreach=False
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: warmup_cosine(s, cfg.warmup_steps, schedule_total, cfg.min_lr_ratio)
    )
    position = Position()
    checkpoints = _checkpoint_dirs(out)
    if checkpoints and not resume:
        raise FileExistsError(
            f"{out} already holds checkpoints {[p.name for p in checkpoints]}; resume, or use a new out_dir"
        )
    if resume and (out / "checkpoints").is_dir():
        for stray in (out / "checkpoints").glob("step-*.tmp"):
            shutil.rmtree(stray)
    if checkpoints:
        position = load_checkpoint(checkpoints[-1], module, optimizer, scheduler, cfg, digest)
    model, optimizer = accelerator.prepare(module, optimizer)
    main = accelerator.is_main_process
    if main:
        out.mkdir(parents=True, exist_ok=True)
    log = _MetricLog(out, position.step, cfg.tensorboard, main)
    bar = tqdm(total=total, initial=position.step, desc="sft", disable=not (cfg.progress and main))

    lengths = prompt_lengths(train, module.batcher.tokenizer, cfg.prompt) if cfg.sort_micro_batches else None
    last_loss = float("nan")
    while position.step < total:
        order = epoch_order(len(train), position.epoch, cfg.run_seed)
        if lengths is not None:  # a step starts at a micro-batch that is a multiple of grad_accum: windows align
            order = sorted_within_steps(order, lengths, per_micro * cfg.grad_accum)
        group = range(position.micro, min(position.micro + cfg.grad_accum, n_micro))
        micro_batches = []
        for j in group:
            lo = j * per_micro + rank * cfg.batch_size
            idx = order[lo : min(lo + cfg.batch_size, (j + 1) * per_micro, len(train))]
            if len(idx) == 0:  # a short last micro-batch on several processes: repeat the first samples
                idx = order[: cfg.batch_size]
            micro_batches.append([train[i] for i in idx])
        step = train_step(accelerator, model, optimizer, scheduler, micro_batches, cfg.grad_clip)

        position.step += 1
        position.micro = group[-1] + 1
        epoch_done = position.epoch
        if position.micro >= n_micro:
            position.epoch, position.micro = position.epoch + 1, 0
        last_loss = step.loss
        if position.step % cfg.log_every == 0 or position.step == total:
            log.write({"step": position.step, "epoch": epoch_done, "loss": step.loss, "lr": step.lrs,
                       "token_accuracy": step.token_accuracy, "grad_norm": step.grad_norm})  # fmt: skip
        due = (cfg.save_every and position.step % cfg.save_every == 0) or position.step == total
        if due:
            accelerator.wait_for_everyone()
            if main:
                save_checkpoint(out, accelerator.unwrap_model(model), optimizer, scheduler, position, cfg, digest)
            accelerator.wait_for_everyone()
        bar.update(1)
        bar.set_postfix(loss=f"{last_loss:.3f}")
        if on_step is not None:
            on_step(position.step)
    bar.close()
    log.close()

    unwrapped = accelerator.unwrap_model(model)
    decisions: dict[str, list[dict[str, Any]]] = {}
    by_decoding = (
        score_both_decodings(
            unwrapped, val, cfg.val_batch_size, decisions, cfg.frontier_targets, cfg.val_tenths, cfg.progress
        )
        if evaluate and main
        else {}
    )
    metrics = by_decoding.get(GRAMMAR if cfg.val_constrained else FREE, {"n": len(val)})
    train_scores = None
    if score_training > 0 and evaluate and main:
        pick = np.random.default_rng([cfg.seed, 11]).permutation(len(train))[: min(score_training, len(train))]
        train_scores = evaluate_policy(
            unwrapped, [train[i] for i in sorted(pick)], cfg.val_batch_size,
            frontiers_only=cfg.frontier_targets, tenths=cfg.val_tenths,
            progress="training decisions" if cfg.progress else "",
        )  # fmt: skip
    final = out / "final"
    if main:
        tmp = out / "final.tmp"
        if tmp.exists():
            shutil.rmtree(tmp)
        unwrapped.save_pretrained(tmp)
        record = {"step": position.step, "val": metrics, "val_by_decoding": by_decoding, "n_train": len(train)}
        if train_scores is not None:
            record["train_free"] = train_scores
        write_json(tmp / EVAL_NAME, record)
        for decoding, lines in decisions.items():  # per held-out decision, for paired comparisons
            text = "".join(json.dumps(x) + "\n" for x in lines)
            write_durable(tmp / decisions_name(decoding), text.encode())
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    accelerator.wait_for_everyone()
    return SFTResult(out, final, position.step, last_loss, metrics, time.perf_counter() - t0)
