"""SFT training speed and memory of the tiny preset on this machine (CPU unless --device cuda).

A random-initialised LM of `--preset` (tiny: Qwen2, hidden 256, 4 layers) and its LoRA, with a
tokenizer trained on a small text, and synthetic samples shaped like the tiny preset's: 16
frames x 15 visual tokens at the LM width, `--entities` scene tokens of the scene encoder's
width (256) and the soft interface. Timed: optimizer steps of `train_step` (forward, backward,
clip, AdamW) after one warm-up step; samples/s counts every sample of every micro-batch. Each
run measures, one after the other and each in a fresh process, the old path (fp32, PEFT's LoRA
adapters), `--precision` alone (default `auto`: bf16 where the CPU has AMX/AVX512-BF16, as
`runtime.precision` picks it) and the new path (`--precision` and `--lora-forward`, default `auto`:
the merged weight W + s·B·A where it takes fewer multiply-adds, `train.lora_forward`), and prints
the ratios. The three paths alternate for `--rounds` rounds (each path's figures: its median
round), so that a change in the machine's load hits all three alike.
Peak memory: each process's maximum resident set (resource.getrusage), and on CUDA torch's peak
allocation. Weights are random: this measures speed, not learning.
Where the time goes (CPU): one more step of each precision runs under torch's profiler, and the
output splits its operator time into matrix products (mm, addmm, bmm, linear's kernels: what AMX
speeds up), attention, and the rest; `precision_bound` is the speed-up that bf16 could give if it
sped up only the matrix products and attention by the ratio measured here (Amdahl's law).
Usage: python benchmarks/train.py [--preset tiny] [--out FILE] [--steps N] [--rounds R] [--batch-size B]
       [--grad-accum A] [--entities N] [--interface soft|text-hint|rich-text] [--precision auto|fp32|bf16]
       [--lora-forward auto|adapters|merged] [--threads T] [--device cpu|cuda]
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _output import emit  # benchmarks/ is on sys.path when a script runs
from accelerate import Accelerator

from softnav.config import load_config
from softnav.geometry import EpisodeFrame
from softnav.policy.config import ProjectorConfig, PromptConfig
from softnav.policy.lm import build_tiny_lm, build_tokenizer
from softnav.runtime import PRECISIONS, RuntimeConfig, bf16_support, mixed_precision, resolve_precision
from softnav.teacher.sft_samples import SFTSample
from softnav.train.config import LORA_FORWARDS, SFTConfig
from softnav.train.lora_forward import use_lora_forward
from softnav.train.sft import build_policy, parameter_groups, train_step
from softnav.types import FRONTIER, OBJECT, Pose, SceneTokens

ENTITY_DIM = 256
VISUAL_TOKENS = 16 * 15


def _texts() -> list[str]:
    rng = np.random.default_rng(0)
    words = (
        "Instruction: Find the chair. Visual memory: tokens, oldest frame first. Scene tokens: frontiers, then"
        " objects. Frontiers: frontier Objects: object You are at heading degrees (0 = start heading, positive ="
        " left). Coordinates are metres from the start: x to the right, y forward. Answer with the coordinate"
        " to go to. Answer: ahead-left behind-right confidence"
    )
    return [words] + [f"{x:.1f}, {y:.1f}" for x, y in rng.uniform(-9, 9, (400, 2))]


def _samples(n: int, entities: int, hidden: int, seed: int) -> list[SFTSample]:
    rng = np.random.default_rng(seed)
    out = []
    n_f = max(1, entities // 4)
    kinds = np.array([FRONTIER] * n_f + [OBJECT] * (entities - n_f))
    for i in range(n):
        positions = np.column_stack([rng.uniform(-8, 8, entities), np.zeros(entities), rng.uniform(-8, 8, entities)])
        target = int(rng.integers(n_f))
        out.append(
            SFTSample(
                episode_id=f"ep-{i}", scene_id=f"scene-{i % 8}", step=0, category="chair",
                instruction="Find the chair.",
                scene=SceneTokens(rng.normal(size=(entities, ENTITY_DIM)).astype(np.float32), kinds, positions,
                                  np.arange(entities), rng.uniform(0, 1, entities).astype(np.float32)),
                agent=Pose((0.0, 0.0, 0.0), 0.3), frame=EpisodeFrame((0.0, 0.0, 0.0), 0.0),
                target_position=positions[target], target_kind=FRONTIER, target_index=target,
                visual=rng.normal(size=(VISUAL_TOKENS, hidden)).astype(np.float16),
            )
        )  # fmt: skip
    return out


def _rss_mb() -> float:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024.0 * 1024.0) if sys.platform == "darwin" else peak / 1024.0


MATRIX_OPS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::_weight_int8pack_mm")
ATTENTION_PREFIX = "aten::_scaled_dot_product"


def _profile_step(step: Any) -> dict[str, float]:
    """Self CPU seconds of one step's operators: matrix products, attention, everything else."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        step()
    parts = {"matrix_products": 0.0, "attention": 0.0, "other": 0.0}
    for event in prof.key_averages():
        seconds = event.self_cpu_time_total / 1e6
        if event.key in MATRIX_OPS:
            parts["matrix_products"] += seconds
        elif event.key.startswith(ATTENTION_PREFIX):
            parts["attention"] += seconds
        else:
            parts["other"] += seconds
    return {key: round(value, 4) for key, value in parts.items()}


def precision_bound(base: dict[str, float], new: dict[str, float]) -> dict[str, float]:
    """Amdahl: the step's speed-up if only matrix products and attention ran at `new`'s speed."""
    fast = ("matrix_products", "attention")
    total = sum(base.values())
    sped = sum(base[k] for k in fast)
    ratio = sped / max(sum(new[k] for k in fast), 1e-9)
    return {
        "fp32_share_matrix_and_attention": round(sped / total, 3),
        "matrix_and_attention_speedup": round(ratio, 2),
        "precision_bound": round(total / (total - sped + sped / ratio), 2),
    }


def measure(args: argparse.Namespace, precision: str, lora_forward: str) -> dict[str, Any]:
    """Samples/s and peak memory of SFT steps at one `runtime.precision` and `sft.lora_forward`, in this process."""
    if args.threads:
        torch.set_num_threads(args.threads)
    device = "cuda" if args.device == "cuda" else "cpu"
    dtype = resolve_precision(RuntimeConfig(precision), device)
    preset = load_config(args.preset)
    lm_cfg = preset.lm  # the preset's LM and LoRA (tiny: hidden 256, 4 layers; full-rank LoRA on every projection)
    rss_start = _rss_mb()
    with tempfile.TemporaryDirectory() as tmp:
        prompt = PromptConfig(interface=args.interface)
        tokenizer = build_tokenizer(_texts(), 512, [prompt.placeholder_token, prompt.delimiter_token])
        build_tiny_lm(lm_cfg, len(tokenizer)).save_pretrained(tmp)
        tokenizer.save_pretrained(tmp)
        cfg = SFTConfig(
            base_lm=tmp, batch_size=args.batch_size, grad_accum=args.grad_accum, lm=lm_cfg, lora=preset.lora,
            prompt=prompt,
            projector=ProjectorConfig(in_dim=ENTITY_DIM, out_dim=lm_cfg.hidden_size), progress=False,
            mixed_precision=mixed_precision(dtype), lora_forward=lora_forward,
        )  # fmt: skip
        per_step = args.batch_size * args.grad_accum
        samples = _samples(per_step * (args.steps + 2), args.entities, lm_cfg.hidden_size, seed=0)
        # as train_sft builds it: accelerate's mixed precision autocasts forward and backward
        accelerator = Accelerator(mixed_precision=cfg.mixed_precision, cpu=args.device == "cpu")
        torch.manual_seed(0)
        module, _ = build_policy(cfg, samples)
        module = module.to(accelerator.device).train()
        merged_layers = use_lora_forward(module.lm, lora_forward)
        optimizer = torch.optim.AdamW(parameter_groups(module, cfg))
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 1.0)

        def micro_batches(step: int) -> list[list[SFTSample]]:
            chunk = samples[step * per_step : (step + 1) * per_step]
            return [chunk[i : i + args.batch_size] for i in range(0, per_step, args.batch_size)]

        seq_len = int(module.batcher(samples[: args.batch_size]).input_ids.shape[1])
        train_step(accelerator, module, optimizer, scheduler, micro_batches(0), cfg.grad_clip)  # warm-up
        if args.device == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        times = []
        for step in range(1, args.steps + 1):
            t0 = time.perf_counter()
            stats = train_step(accelerator, module, optimizer, scheduler, micro_batches(step), cfg.grad_clip)
            if args.device == "cuda":
                torch.cuda.synchronize()
            times.append(time.perf_counter() - t0)
        breakdown = _profile_step(lambda: train_step(accelerator, module, optimizer, scheduler,
                                                      micro_batches(args.steps + 1), cfg.grad_clip))  # fmt: skip
        trainable = sum(p.numel() for p in module.parameters() if p.requires_grad)
        total = sum(p.numel() for p in module.parameters())
    step_s = float(np.median(times))
    result = {
        "precision": precision,
        "lora_forward": lora_forward,
        "lora_layers_that_can_merge": merged_layers,
        "dtype": str(dtype).removeprefix("torch."),
        "mixed_precision": cfg.mixed_precision,
        "device": str(accelerator.device),
        "threads": torch.get_num_threads(),
        "sequence_length": seq_len,
        "parameters": total,
        "trainable_parameters": trainable,
        "steps_timed": args.steps,
        "optimizer_step_s": round(step_s, 4),
        "optimizer_step_s_all": [round(t, 4) for t in times],
        "samples_per_s": round(per_step / step_s, 3),
        "last_loss": round(stats.loss, 4),
        "peak_rss_mb": round(_rss_mb(), 1),
        "rss_at_start_mb": round(rss_start, 1),
        "operator_seconds": breakdown,
    }
    if args.device == "cuda":
        result["cuda_peak_allocated_mb"] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--preset", default="tiny", help="the preset whose LM and LoRA are trained")
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=3, help="fresh processes per path, alternating")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--grad-accum", type=int, default=4)
    parser.add_argument("--entities", type=int, default=32)
    parser.add_argument("--interface", default="soft", choices=("soft", "text-hint", "rich-text"))
    parser.add_argument("--precision", default="auto", choices=PRECISIONS, help="measured next to fp32")
    parser.add_argument("--lora-forward", default="auto", choices=LORA_FORWARDS, help="the new path's sft.lora_forward")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    args = parser.parse_args()
    if min(args.steps, args.rounds, args.batch_size, args.grad_accum, args.entities) < 1:
        parser.error("--steps, --rounds, --batch-size, --grad-accum and --entities must be >= 1")
    # one fresh process per path: accelerate's state is per process, and so is the peak RSS
    context = multiprocessing.get_context("spawn")
    paths = {
        "old": ("fp32", "adapters"),
        "precision": (args.precision, "adapters"),
        "new": (args.precision, args.lora_forward),
    }
    # the paths alternate round by round, so that a change in the machine's load hits all alike;
    # each path's figures are those of its median round
    rounds: dict[str, list[dict[str, Any]]] = {name: [] for name in paths}
    for _ in range(args.rounds):
        for name, (precision, lora_forward) in paths.items():
            with context.Pool(1) as pool:
                rounds[name].append(pool.apply(measure, (args, precision, lora_forward)))
    runs = {name: sorted(done, key=lambda r: r["samples_per_s"])[len(done) // 2] for name, done in rounds.items()}
    for name, done in rounds.items():
        runs[name]["samples_per_s_rounds"] = [r["samples_per_s"] for r in done]
    base, precision_only, new = runs["old"], runs["precision"], runs["new"]
    lora = load_config(args.preset).lora
    result = {
        "benchmark": "train_sft_tiny",
        "platform": platform.platform(),
        "cpu_bf16": bf16_support(args.device)[1],
        "load_average_1min": round(os.getloadavg()[0], 2),  # other jobs on the machine make figures noisy
        "interface": args.interface,
        "preset": args.preset,
        "lora": {"r": lora.r, "target_modules": list(lora.target_modules)},
        "rounds": args.rounds,
        "batch_size": args.batch_size,
        "grad_accum": args.grad_accum,
        "entities": args.entities,
        "visual_tokens": VISUAL_TOKENS,
        "precision": args.precision,
        "lora_forward": args.lora_forward,
        "old_path": {"precision": "fp32", "lora_forward": "adapters"},
        "samples_per_s": new["samples_per_s"],
        "samples_per_s_fp32": base["samples_per_s"],  # the old path
        "speedup_vs_fp32": round(new["samples_per_s"] / base["samples_per_s"], 2),
        "samples_per_s_precision_only": precision_only["samples_per_s"],
        "speedup_precision_only": round(precision_only["samples_per_s"] / base["samples_per_s"], 2),
        "speedup_lora_forward": round(new["samples_per_s"] / precision_only["samples_per_s"], 2),
        "peak_rss_mb": new["peak_rss_mb"],
        "peak_rss_mb_fp32": base["peak_rss_mb"],
        **precision_bound(base["operator_seconds"], precision_only["operator_seconds"]),
        "runs": runs,
    }
    print(
        f"{args.interface}: {new['samples_per_s']} samples/s at {new['dtype']} with lora_forward={args.lora_forward}"
        f" vs {base['samples_per_s']} at fp32 with PEFT's adapters ({result['speedup_vs_fp32']}x: precision"
        f" {result['speedup_precision_only']}x, then the LoRA forward {result['speedup_lora_forward']}x); peak RSS"
        f" {new['peak_rss_mb']} vs {base['peak_rss_mb']} MB; matrix products + attention are"
        f" {result['fp32_share_matrix_and_attention']:.0%} of an fp32 step and run"
        f" {result['matrix_and_attention_speedup']}x faster at {precision_only['dtype']}, so precision alone can"
        f" give at most {result['precision_bound']}x",
        file=sys.stderr,
    )
    emit(result, args.out)


if __name__ == "__main__":
    main()
