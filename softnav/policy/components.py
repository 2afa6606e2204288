"""Everything the SoftNav agent runs at a decision, frozen: `PolicyComponents`.

`build_random_components` serves tests and the latency benchmark (latency does not depend on
training); the paper preset's visual backbone there is DINOv3 ViT-B/16's architecture with
random weights, since its real weights load from a local path only. Trained components are
loaded from a checkpoint directory by `softnav.evaluate.checkpoints.load_components` (it reads
the trainer's output format, which `policy` does not import). Zero-shot variants (Text-Hint:
the paper's base VLM "without LoRA or additional training") use the base LM alone.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from transformers import AutoConfig, AutoModel, PreTrainedTokenizerBase

from softnav.encoders.config import VisualConfig
from softnav.encoders.scene import SceneEncoder
from softnav.encoders.text import TextEncoder, default_model_path
from softnav.encoders.visual import VisualStream
from softnav.errors import SoftNavError
from softnav.geometry import format_coordinate
from softnav.policy.config import LMConfig, PromptConfig
from softnav.policy.info import count, parameter_counts
from softnav.policy.lm import (
    apply_lora,
    build_meta_paper_lm,
    build_tiny_lm,
    build_tokenizer,
    qwen2_5_vl_3b_config,
    torch_dtype,
)
from softnav.policy.projector import Projector, build_projector
from softnav.policy.prompts import INTERFACES
from softnav.policy.selector import TokenSelector

# DINOv3 ViT-B/16's architecture (the paper's backbone), for random stand-ins and counts.
VITB16 = {"hidden_size": 768, "num_layers": 12, "num_heads": 12, "intermediate_size": 3072, "patch_size": 16}
VITB16_REGISTERS = 4
RANDOM_TOKENIZER_VOCAB = 512  # the random components' BPE vocabulary (the trained base LM's is 1024)
TINY_BASE_VOCAB = 1024  # BaseLMConfig.vocab_size: the tiny LM's vocabulary for parameter counts


class ComponentError(SoftNavError, ValueError):
    """A checkpoint directory lacks a part, or its parts disagree with each other or the config."""


@dataclass
class PolicyComponents:
    """The frozen parts of one SoftNav agent, all in eval mode on one device."""

    visual: VisualStream
    scene_encoder: SceneEncoder
    projector: Projector | None  # None for the text interfaces
    selector: TokenSelector | None  # None unless the policy was trained with one
    lm: nn.Module  # the causal LM, with LoRA (a PeftModel) unless zero-shot
    tokenizer: PreTrainedTokenizerBase
    prompt: PromptConfig  # the prompt the policy was trained with (the agent may switch interface if zero-shot)
    trained_interface: str | None  # the interface LoRA/projector were trained for; None = zero-shot base LM
    device: torch.device

    @property
    def text_encoder(self) -> TextEncoder:
        return self.scene_encoder.text_encoder

    def freeze(self) -> PolicyComponents:
        """Every part frozen and in eval mode (nothing here is trained at decision time)."""
        for module in (self.visual, self.scene_encoder, self.projector, self.selector, self.lm):
            if module is not None:
                module.requires_grad_(False)
                module.eval()
        return self


# --------------------------------------------------------------------------- random components


def random_tokenizer_texts(prompt: PromptConfig, seed: int = 0) -> list[str]:
    """A small corpus with every word the prompt templates write, and coordinates digit by digit."""
    rng = np.random.default_rng(seed)
    lines = [
        prompt.instruction_template.format(category="chair"),
        "Instruction: Visual memory: tokens, oldest frame first. Scene tokens: frontiers, then objects.",
        "Frontiers: none Objects: none frontier object m ahead ahead-left left behind-left behind behind-right"
        " right ahead-right confidence",
        "You are at heading degrees (0 = start heading, positive = left).",
        "Coordinates are metres from the start: x to the right, y forward. Answer with the coordinate to go to.",
        "Answer:",
    ]
    lines += [format_coordinate(float(x), float(y)) for x, y in rng.uniform(-20, 20, (64, 2))]
    return lines


def random_visual_config(cfg: VisualConfig, lm_preset: str) -> VisualConfig:
    """The visual config a random build uses: the paper preset gets ViT-B/16's architecture."""
    if lm_preset == "qwen2_5_vl_3b" and cfg.backbone_path is None:
        return dataclasses.replace(cfg, **VITB16, num_register_tokens=VITB16_REGISTERS)
    return cfg


def _random_lm(cfg: LMConfig, vocab_size: int, device: torch.device) -> nn.Module:
    if cfg.preset == "tiny":
        return build_tiny_lm(cfg, vocab_size).to(device)
    if cfg.preset == "qwen2_5_vl_3b":
        from transformers import Qwen2_5_VLForConditionalGeneration

        with torch.random.fork_rng(devices=[]), torch.device(device):
            torch.manual_seed(cfg.seed)
            # directly in lm.dtype: building the 3B in fp32 and casting peaked at 16.8 GB
            return Qwen2_5_VLForConditionalGeneration._from_config(qwen2_5_vl_3b_config(), dtype=torch_dtype(cfg.dtype))
    raise ComponentError(f"LM preset {cfg.preset!r} is unknown; expected 'tiny' or 'qwen2_5_vl_3b'")


def build_random_components(
    cfg: Any, interface: str | None = None, *, lora: bool = True, device: str | torch.device = "cpu"
) -> PolicyComponents:
    """Seeded random parts shaped by `cfg` (a `softnav.config.Config`), for tests and latency.

    `interface` defaults to `cfg.prompt.interface`; the projector exists for ``soft`` only and the
    selector when `cfg.selector.enabled`. `lora=False` gives the zero-shot shape (no adapters).
    """
    interface = interface or cfg.prompt.interface
    if interface not in INTERFACES:
        raise ComponentError(f"interface {interface!r} is unknown; expected one of {INTERFACES}")
    dev = torch.device(device)
    prompt = dataclasses.replace(cfg.prompt, interface=interface)
    tokenizer = build_tokenizer(
        random_tokenizer_texts(prompt, cfg.seed),
        RANDOM_TOKENIZER_VOCAB,
        [prompt.placeholder_token, prompt.delimiter_token],
    )
    dtype = torch_dtype(cfg.lm.dtype)
    visual = VisualStream(random_visual_config(cfg.visual, cfg.lm.preset)).to(dev)
    scene_encoder = SceneEncoder(cfg.scene_encoder).to(dev)
    lm = _random_lm(cfg.lm, len(tokenizer), dev)
    if lora:
        lm = apply_lora(lm, cfg.lora)
    projector = None
    if interface == "soft":
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            projector = build_projector(cfg.projector).to(dev, dtype)
    selector = None
    if cfg.selector.enabled:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            selector = TokenSelector(cfg.scene_encoder.embed_dim, cfg.scene_encoder.text_dim, cfg.selector).to(dev)
    return PolicyComponents(
        visual=visual,
        scene_encoder=scene_encoder,
        projector=projector,
        selector=selector,
        lm=lm,
        tokenizer=tokenizer,
        prompt=prompt,
        trained_interface=interface if lora else None,
        device=dev,
    ).freeze()


def _check_widths(
    scene_encoder: SceneEncoder,
    visual: VisualStream,
    projector: Projector | None,
    selector: TokenSelector | None,
    lm: nn.Module,
    where: Path,
) -> None:
    hidden = int(lm.get_input_embeddings().embedding_dim)
    checks = [("visual.lm_width", visual.cfg.lm_width, "the LM's hidden size", hidden)]
    if projector is not None:
        checks.append(("projector.in_dim", projector.in_dim, "encoder embed_dim", scene_encoder.cfg.embed_dim))
        checks.append(("projector.out_dim", projector.out_dim, "the LM's hidden size", hidden))
    if selector is not None:
        checks.append(("selector.entity_dim", selector.entity_dim, "encoder embed_dim", scene_encoder.cfg.embed_dim))
    for name_a, a, name_b, b in checks:
        if a != b:
            raise ComponentError(f"checkpoint {where}: {name_a} = {a} but {name_b} = {b}; they must be equal")


# --------------------------------------------------------------------------- parameter counts


def _meta_visual(cfg: VisualConfig, lm_preset: str) -> tuple[int, int]:
    """(backbone, compression + merger) parameters of the visual stream, built on the meta device."""
    vcfg = random_visual_config(cfg, lm_preset)
    if vcfg.backbone_path is not None:
        config = AutoConfig.from_pretrained(vcfg.backbone_path, local_files_only=True)
        vcfg = dataclasses.replace(
            vcfg,
            backbone_path=None,
            hidden_size=config.hidden_size,
            num_layers=config.num_hidden_layers,
            num_heads=config.num_attention_heads,
            intermediate_size=config.intermediate_size,
            patch_size=config.patch_size,
            num_register_tokens=config.num_register_tokens,
        )
    with torch.device("meta"):
        stream = VisualStream(vcfg)
    backbone = count(stream.backbone)
    return backbone, count(stream) - backbone


def _meta_text_encoder(cfg: Any) -> int:
    path = cfg.scene_encoder.text.model_path or default_model_path()
    config = AutoConfig.from_pretrained(str(path), local_files_only=True)
    with torch.device("meta"):
        return count(AutoModel.from_config(config))


def component_parameter_counts(cfg: Any) -> dict[str, int]:
    """Parameters per part for a config, without weights (meta device): what `softnav info` prints.

    `projector`, `lora`, `trainable` (projector + LoRA + selector) and `total` (every part: LM,
    LoRA, projector, selector, visual stream, scene encoder, text encoder), plus per-part keys.
    `policy_total` is LM + projector + LoRA, the figure `policy.info.parameter_counts` calls total.
    """
    with torch.device("meta"):
        projector = build_projector(cfg.projector)
        if cfg.lm.preset == "tiny":
            lm = build_tiny_lm(cfg.lm, TINY_BASE_VOCAB)
        elif cfg.lm.preset == "qwen2_5_vl_3b":
            lm = None
        else:
            raise ComponentError(f"LM preset {cfg.lm.preset!r} is unknown; expected 'tiny' or 'qwen2_5_vl_3b'")
        encoder = SceneEncoder(cfg.scene_encoder)
        selector = (
            TokenSelector(cfg.scene_encoder.embed_dim, cfg.scene_encoder.text_dim, cfg.selector)
            if cfg.selector.enabled
            else None
        )
    counts = parameter_counts(lm if lm is not None else build_meta_paper_lm(), projector, cfg.lora, cfg.projector)
    backbone, heads = _meta_visual(cfg.visual, cfg.lm.preset)
    n_selector = 0 if selector is None else count(selector)
    text = _meta_text_encoder(cfg)
    scene = count(encoder)
    lm_base = counts["total"] - counts["projector"] - counts["lora"]
    return {
        "projector": counts["projector"],
        "lora": counts["lora"],
        "selector": n_selector,
        "trainable": counts["trainable"] + n_selector,
        "total": counts["total"] + n_selector + backbone + heads + scene + text,
        "policy_total": counts["total"],
        "lm": lm_base,
        "language_model": counts["language_model"],
        "vision_tower": counts["vision_tower"],
        "visual": backbone + heads,
        "visual_backbone": backbone,
        "visual_heads": heads,
        "scene_encoder": scene,
        "text_encoder": text,
        "lora_suffix_match": counts["lora_suffix_match"],
        "lora_suffix_match_with_dinov3": counts["lora_suffix_match_with_dinov3"],
    }
