"""Pretrain the tiny preset's base LM: corpus -> tokenizer -> Qwen2 with next-token loss, on CPU.

The paper starts from a pretrained VLM; the tiny preset has none, so it trains a few-million-
parameter Qwen2 on `teacher.corpus` (train homes only) for a few minutes. Documents are joined
with the end-of-text token and cut into fixed blocks; a seeded share of blocks is held out to
report the loss before and after. The output directory is a plain HF model + tokenizer
(`save_pretrained`), which `SFTConfig.base_lm` points at.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from tqdm import tqdm

from softnav._configbase import to_dict
from softnav.policy.lm import build_tiny_lm, build_tokenizer
from softnav.teacher.corpus import build_corpus
from softnav.train.config import BaseLMConfig
from softnav.train.sft import warmup_cosine

if TYPE_CHECKING:
    from softnav.sim.homes import HomeSpec

CONFIG_NAME = "base_lm_config.json"
LOG_NAME = "base_lm_log.jsonl"
SUMMARY_NAME = "base_lm_summary.json"


@dataclass
class BaseLMResult:
    out_dir: Path
    eval_loss_before: float
    eval_loss_after: float
    train_loss_first: float
    train_loss_last: float
    n_documents: int
    n_tokens: int
    vocab_size: int
    parameters: int
    seconds: float


def token_blocks(ids: Sequence[Sequence[int]], eos_id: int, seq_len: int) -> torch.Tensor:
    """(n_blocks, seq_len) of the documents joined by `eos_id`; the ragged tail is dropped."""
    stream = [t for doc in ids for t in (*doc, eos_id)]
    n = len(stream) // seq_len
    if n == 0:
        raise ValueError(f"the corpus has {len(stream)} tokens, fewer than one block of seq_len {seq_len}")
    return torch.tensor(stream[: n * seq_len], dtype=torch.long).view(n, seq_len)


@torch.no_grad()
def block_loss(model: torch.nn.Module, blocks: torch.Tensor, batch_size: int) -> float:
    """Mean next-token loss over blocks (every position but the first of each block)."""
    was_training = model.training
    model.eval()
    total = 0.0
    for start in range(0, len(blocks), batch_size):
        chunk = blocks[start : start + batch_size]
        total += float(model(input_ids=chunk, labels=chunk).loss) * len(chunk)
    model.train(was_training)
    return total / len(blocks)


def train_base_lm(homes: Sequence[HomeSpec], out_dir: str | Path, cfg: BaseLMConfig, seed: int) -> BaseLMResult:
    """Corpus from `homes` (train split only), tokenizer, pretraining; model + tokenizer saved to `out_dir`."""
    cfg.validate()
    t0 = time.perf_counter()
    out = Path(out_dir)
    c = cfg.corpus
    docs = build_corpus(homes, seed=seed, arithmetic=c.arithmetic, layouts=c.layouts,
                        questions_per_layout=c.questions_per_layout, rooms=c.rooms,
                        delimiter=cfg.delimiter_token)  # fmt: skip
    tokenizer = build_tokenizer(docs, cfg.vocab_size, [cfg.placeholder_token, cfg.delimiter_token])
    ids = tokenizer(docs, add_special_tokens=False)["input_ids"]
    blocks = token_blocks(ids, int(tokenizer.eos_token_id), cfg.seq_len)
    order = np.random.default_rng([seed, 1]).permutation(len(blocks))
    n_eval = max(1, min(cfg.max_eval_blocks, round(cfg.eval_fraction * len(blocks))))
    if len(blocks) - n_eval < 1:
        raise ValueError(f"the corpus gives only {len(blocks)} blocks of {cfg.seq_len} tokens; too few to train on")
    eval_blocks, train_blocks = blocks[order[:n_eval]], blocks[order[n_eval:]]

    lm_cfg = dataclasses.replace(cfg.lm, seed=seed)
    model = build_tiny_lm(lm_cfg, vocab_size=len(tokenizer))
    model.train()
    decay = [p for p in model.parameters() if p.ndim >= 2]
    flat = [p for p in model.parameters() if p.ndim < 2]
    optimizer = torch.optim.AdamW(
        [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": flat, "weight_decay": 0.0}], lr=cfg.lr
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: warmup_cosine(s, cfg.warmup_steps, cfg.steps, cfg.min_lr_ratio)
    )
    loss_before = block_loss(model, eval_blocks, cfg.batch_size)
    rng = np.random.default_rng([seed, 2])
    tmp = out.with_name(out.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    losses: list[float] = []
    with torch.random.fork_rng(devices=[]), open(tmp / LOG_NAME, "w") as log:
        torch.manual_seed(seed)
        for step in tqdm(range(cfg.steps), desc="base-lm", disable=not cfg.progress):
            batch = train_blocks[torch.as_tensor(rng.integers(0, len(train_blocks), cfg.batch_size))]
            loss = model(input_ids=batch, labels=batch).loss
            loss.backward()
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            lr = optimizer.param_groups[0]["lr"]
            optimizer.step()
            scheduler.step()
            optimizer.zero_grad(set_to_none=True)
            losses.append(float(loss.detach()))
            log.write(json.dumps({"step": step + 1, "loss": losses[-1], "lr": lr}) + "\n")
    loss_after = block_loss(model, eval_blocks, cfg.batch_size)

    model.save_pretrained(str(tmp))
    tokenizer.save_pretrained(str(tmp))
    (tmp / CONFIG_NAME).write_text(json.dumps({"config": to_dict(cfg), "seed": seed}, indent=1))
    result = BaseLMResult(
        out_dir=out,
        eval_loss_before=loss_before,
        eval_loss_after=loss_after,
        train_loss_first=losses[0],
        train_loss_last=float(np.mean(losses[-max(1, min(20, len(losses) // 5)) :])),
        n_documents=len(docs),
        n_tokens=int(blocks.numel()),
        vocab_size=len(tokenizer),
        parameters=sum(p.numel() for p in model.parameters()),
        seconds=time.perf_counter() - t0,
    )
    summary = {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(result).items()}
    (tmp / SUMMARY_NAME).write_text(json.dumps(summary, indent=1))
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    if not math.isfinite(loss_after):
        raise RuntimeError(f"base-LM pretraining diverged: held-out loss is {loss_after}")
    return result
