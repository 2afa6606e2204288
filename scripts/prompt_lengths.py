"""Prompt lengths of an SFT pool under each interface, and the share of padding in its batches.

Why Text-Hint + LoRA costs several times SoftNav's SFT step: every entity is a line of text instead
of one soft token. Each sample is built as the trainer builds it (`train.data.sample_to_inputs`), so
the lengths count the visual-memory and soft-token placeholders too. Padding is measured for
batches of the preset's `sft.batch_size` drawn at random (the trainer's order), for the same order
with each optimizer step's samples sorted by length (`sft.sort_micro_batches`), and, for
comparison, for batches of the whole pool sorted by length.

Run: python scripts/prompt_lengths.py SAMPLES_DIR BASE_LM_DIR [--preset tiny] [--interfaces soft text-hint]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from softnav.config import load_config
from softnav.policy.lm import load_tokenizer
from softnav.teacher.sft_samples import load_sft_samples
from softnav.train.data import padding_share, prompt_lengths, sorted_within_steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("samples", type=Path, help="an SFT sample pool (softnav train sft-samples --out)")
    parser.add_argument("base_lm", type=Path, help="the base LM directory whose tokenizer writes the prompts")
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--interfaces", nargs="+", default=["soft", "text-hint"])
    parser.add_argument("--seed", type=int, default=0, help="seed of the random batch order")
    args = parser.parse_args()
    cfg = load_config(args.preset)
    samples = load_sft_samples(args.samples)
    tokenizer = load_tokenizer(args.base_lm)  # the lengths need no weights: every interface shares the LM's tokenizer
    out: dict[str, object] = {
        "samples": str(args.samples), "n": len(samples), "batch_size": cfg.sft.batch_size,
        "grad_accum": cfg.sft.grad_accum,
    }  # fmt: skip
    for interface in args.interfaces:
        sft = cfg.sft_config(interface, base_lm_dir=str(args.base_lm))
        lengths = prompt_lengths(samples, tokenizer, sft.prompt)
        order = np.random.default_rng(args.seed).permutation(len(lengths))
        step_sorted = sorted_within_steps(order, lengths, cfg.sft.batch_size * cfg.sft.grad_accum)
        out[interface] = {
            "tokens_min": int(lengths.min()), "tokens_median": float(np.median(lengths)),
            "tokens_max": int(lengths.max()), "tokens_mean": float(lengths.mean()),
            "padding_share_random_batches": round(padding_share(lengths[order], cfg.sft.batch_size), 4),
            "padding_share_step_sorted_batches": round(padding_share(lengths[step_sorted], cfg.sft.batch_size), 4),
            "padding_share_sorted_batches": round(padding_share(np.sort(lengths), cfg.sft.batch_size), 4),
        }  # fmt: skip
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
