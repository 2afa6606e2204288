"""Tiny base LMs and synthetic SFT samples for the training tests (hidden 64, 2 layers)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from softnav.geometry import EpisodeFrame
from softnav.policy.config import LMConfig, LoRAConfig, ProjectorConfig, PromptConfig, SelectorConfig
from softnav.policy.lm import build_tiny_lm, build_tokenizer
from softnav.teacher.sft_samples import SFTSample
from softnav.train.config import SFTConfig
from softnav.types import FRONTIER, OBJECT, Pose, SceneTokens

ENTITY_DIM = 32
HIDDEN = 64
TEXT_DIM = 12
TINY_LM = LMConfig(hidden_size=HIDDEN, num_layers=2, num_heads=4, num_kv_heads=2, intermediate_size=128, seed=0)


def tiny_texts() -> list[str]:
    rng = np.random.default_rng(0)
    lines = [
        "Instruction: Find the chair. Frontiers: Objects: none. You are at 0.5, 3.2, heading 30 degrees"
        " (0 = start heading, positive = left). Coordinates are metres from the start: x to the right,"
        " y forward. Answer with the coordinate to go to. Answer: Visual memory tokens, oldest frame first."
        " Scene tokens: frontiers, then objects. frontier object m ahead-left behind-right confidence"
    ]
    lines += [f"{x:.1f}, {y:.1f}" for x, y in rng.uniform(-9, 9, (50, 2))]
    return lines


def make_base_lm(directory: Path) -> Path:
    """A random tiny Qwen2 + tokenizer saved like `train_base_lm` saves one (no pretraining)."""
    prompt = PromptConfig()
    tokenizer = build_tokenizer(tiny_texts(), 300, [prompt.placeholder_token, prompt.delimiter_token])
    model = build_tiny_lm(TINY_LM, vocab_size=len(tokenizer))
    model.save_pretrained(str(directory))
    tokenizer.save_pretrained(str(directory))
    return directory


def make_sample(rng: np.random.Generator, episode: str, scene: str, step: int, visual: bool = True) -> SFTSample:
    n_f, n_o = int(rng.integers(1, 4)), int(rng.integers(0, 3))
    n = n_f + n_o
    kinds = np.array([FRONTIER] * n_f + [OBJECT] * n_o)
    positions = np.column_stack([rng.uniform(-5, 5, n), np.zeros(n), rng.uniform(-5, 5, n)])
    tokens = SceneTokens(
        embeddings=rng.normal(size=(n, ENTITY_DIM)).astype(np.float32),
        kinds=kinds,
        positions=positions,
        entity_ids=np.arange(n),
        scores=rng.uniform(0, 1, n).astype(np.float32) if step % 2 else None,
    )
    frame = EpisodeFrame(
        (float(rng.uniform(-1, 1)), 0.0, float(rng.uniform(-1, 1))), float(rng.uniform(-math.pi, math.pi))
    )
    target = int(rng.integers(n))
    return SFTSample(
        episode_id=episode,
        scene_id=scene,
        step=step,
        category="chair",
        instruction="Find the chair.",
        scene=tokens,
        agent=Pose((float(rng.uniform(-2, 2)), 0.0, float(rng.uniform(-2, 2))), float(rng.uniform(-3, 3))),
        frame=frame,
        target_position=positions[target],
        target_kind=int(kinds[target]),
        target_index=target,
        visual=rng.normal(size=(3, HIDDEN)).astype(np.float16) if visual else None,
        instruction_embedding=rng.normal(size=TEXT_DIM).astype(np.float32),
        extra={"teacher": "oracle"},
    )


def make_samples(n_scenes: int = 3, per_scene: int = 4, seed: int = 0) -> list[SFTSample]:
    rng = np.random.default_rng(seed)
    out = []
    for s in range(n_scenes):
        for k in range(per_scene):
            out.append(make_sample(rng, f"ep-{s}-{k // 2}", f"scene-{s}", k, visual=k % 3 != 2))
    return out


def tiny_sft_config(base_lm: Path, interface: str = "soft", selector: bool = False, **overrides) -> SFTConfig:
    cfg = SFTConfig(
        base_lm=str(base_lm),
        epochs=2,
        batch_size=2,
        grad_accum=2,
        warmup_steps=2,
        save_every=2,
        val_fraction=0.3,
        val_batch_size=4,
        progress=False,
        tensorboard=False,
        lm=TINY_LM,
        lora=LoRAConfig(r=4, alpha=8, dropout=0.1),
        projector=ProjectorConfig(in_dim=ENTITY_DIM, out_dim=HIDDEN),
        prompt=PromptConfig(interface=interface),
        selector=SelectorConfig(enabled=selector, k=2, hidden_dim=8, num_heads=2),
        projector_lr=1e-2,
        lora_lr=1e-2,
        selector_lr=1e-2,
    )
    for key, value in overrides.items():
        setattr(cfg, key, value)
    return cfg


def one_thread():
    """Tiny matmuls run fastest on one thread, most of all on a shared, busy machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def write_random_checkpoint(root: Path, cfg) -> Path:
    """A SoftNav checkpoint of random parts (scene encoder, base LM, projector, LoRA) laid out as
    the SFT trainer writes it: encoder/, base_lm/, policy/final/."""
    from softnav._configbase import to_dict
    from softnav.policy.lm import apply_lora
    from softnav.policy.policy import PolicyConfig, SoftNavPolicy, load_base_lm
    from softnav.train.data import SFTCollator

    parts = SoftNavPolicy.random(cfg, "soft", lora=False)
    parts.scene_encoder.save_pretrained(root / "encoder")
    parts.lm.save_pretrained(str(root / "base_lm"))
    parts.tokenizer.save_pretrained(str(root / "base_lm"))
    sft = SFTConfig(base_lm=str(root / "base_lm"), lm=cfg.lm, lora=cfg.lora, projector=cfg.projector, prompt=cfg.prompt)
    lm, tokenizer = load_base_lm(sft.lm, sft.base_lm)
    policy = SoftNavPolicy(
        apply_lora(lm, cfg.lora), tokenizer, PolicyConfig.of(sft), projector=parts.projector,
        trained_interface="soft", recipe=to_dict(sft), batcher=SFTCollator(tokenizer, cfg.prompt),
    )  # fmt: skip
    policy.save_pretrained(root / "policy" / "final")
    return root
