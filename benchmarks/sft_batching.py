"""SFT speed with each optimizer step's micro-batches cut in random order or sorted by prompt length.

`sft.sort_micro_batches` keeps every step's samples and only changes how they are cut into
micro-batches, so the two paths train on the same data per step; what differs is padding. This
times both on a real SFT pool (the study's `softnav train sft-samples` output) and its base LM,
with the preset's recipe for `--interface`: the steps of the trainer's epoch-0 order, each step's
samples run once cut the trainer's old way and once sorted, alternately, so that a change of load
on a shared machine hits both paths alike. Reported: seconds per optimizer step (median), samples/s,
the share of padding in the tokens each path processes, and the ratio of the two speeds.

Usage: python benchmarks/sft_batching.py SAMPLES_DIR BASE_LM_DIR [--interface text-hint] [--steps 6]
       [--preset tiny] [--threads T] [--out FILE]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
from _output import emit  # benchmarks/ is on sys.path when a script runs
from accelerate import Accelerator

from softnav.config import load_config
from softnav.teacher.sft_samples import SFTSample, load_sft_samples
from softnav.train.data import epoch_order, lm_decisions, padding_share, prompt_lengths, sorted_within_steps
from softnav.train.sft import build_policy, parameter_groups, train_step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("samples", type=Path, help="an SFT sample pool (softnav train sft-samples --out)")
    parser.add_argument("base_lm", type=Path, help="the base LM directory (softnav train base-lm --out)")
    parser.add_argument("--interface", default="text-hint", choices=("soft", "text-hint", "rich-text"))
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--steps", type=int, default=6, help="optimizer steps timed per path")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    if args.steps < 1:
        parser.error("--steps must be >= 1")
    for path in (args.samples, args.base_lm):
        if not path.is_dir():
            parser.error(f"{path} is not a directory")
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = load_config(args.preset).sft_config(args.interface, base_lm_dir=str(args.base_lm))
    train: list[SFTSample] = lm_decisions(load_sft_samples(args.samples), cfg.frontier_targets)
    per_step = cfg.batch_size * cfg.grad_accum
    if len(train) < per_step * (args.steps + 1):
        parser.error(f"{args.samples} has {len(train)} usable samples; {per_step * (args.steps + 1)} are needed")
    accelerator = Accelerator(mixed_precision=cfg.mixed_precision, cpu=True)
    torch.manual_seed(0)
    module, tokenizer = build_policy(cfg, train)
    module = module.to(accelerator.device).train()
    optimizer = torch.optim.AdamW(parameter_groups(module, cfg))
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 1.0)
    lengths = prompt_lengths(train, tokenizer, cfg.prompt)
    plain = epoch_order(len(train), 0, cfg.run_seed)[: per_step * (args.steps + 1)]
    orders = {"random": plain, "sorted": sorted_within_steps(plain, lengths, per_step)}

    def cut(order: np.ndarray, step: int) -> list[list[int]]:
        window = order[step * per_step : (step + 1) * per_step]
        return [list(window[i : i + cfg.batch_size]) for i in range(0, per_step, cfg.batch_size)]

    def run(path: str, step: int) -> float:
        batches = [[train[i] for i in b] for b in cut(orders[path], step)]
        t0 = time.perf_counter()
        train_step(accelerator, module, optimizer, scheduler, batches, cfg.grad_clip)
        return time.perf_counter() - t0

    run("random", 0)  # warm-up
    times: dict[str, list[float]] = {"random": [], "sorted": []}
    for step in range(1, args.steps + 1):
        for path in ("random", "sorted") if step % 2 else ("sorted", "random"):  # alternate which goes first
            times[path].append(run(path, step))
    paths = {}
    for path, order in orders.items():
        batches = [b for s in range(1, args.steps + 1) for b in cut(order, s)]
        step_s = float(np.median(times[path]))
        paths[path] = {
            "optimizer_step_s": round(step_s, 3),
            "optimizer_step_s_all": [round(t, 3) for t in times[path]],
            "samples_per_s": round(per_step / step_s, 3),
            "padding_share": round(padding_share(lengths[order[per_step:]], cfg.batch_size), 4),  # the timed steps
            "tokens_processed_per_step": int(sum(int(lengths[b].max()) * len(b) for b in batches) / args.steps),
        }
    result = {
        "benchmark": "sft_micro_batch_order",
        "platform": platform.platform(),
        "load_average_1min": round(os.getloadavg()[0], 2),  # other jobs on the machine make figures noisy
        "samples": str(args.samples),
        "interface": args.interface,
        "preset": args.preset,
        "mixed_precision": cfg.mixed_precision,
        "threads": torch.get_num_threads(),
        "batch_size": cfg.batch_size,
        "grad_accum": cfg.grad_accum,
        "steps_timed": args.steps,
        "prompt_tokens_median": float(np.median(lengths)),
        "speedup_sorted_vs_random": round(paths["random"]["optimizer_step_s"] / paths["sorted"]["optimizer_step_s"], 2),
        "paths": paths,
    }
    print(
        f"{args.interface}: {paths['sorted']['samples_per_s']} samples/s sorted vs {paths['random']['samples_per_s']}"
        f" random ({result['speedup_sorted_vs_random']}x); padding {paths['sorted']['padding_share']:.0%} vs"
        f" {paths['random']['padding_share']:.0%}",
        file=sys.stderr,
    )
    emit(result, args.out)


if __name__ == "__main__":
    main()
