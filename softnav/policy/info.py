"""Parameter counts of the policy: the paper preset is built on the meta device (no weights, no memory).

The paper quotes ~4M (projector) + ~13M (LoRA). Counting LoRA as r·(in + out) per adapted
linear layer: the projector is 3.97M; LoRA on the language model's q/v/up/down projections only is
9.36M. The ~13M is what plain suffix matching of the same four names gives once it also reaches
the Qwen2.5-VL vision tower's MLPs (+2.41M) and a DINOv3 ViT-B/16 backbone's q/v/up/down
(+1.03M): 12.80M. `parameter_counts` reports those alternatives next to the main figures.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Iterable
from typing import Any

import torch
from peft import PeftModel
from torch import nn
from transformers import AutoConfig, AutoModel, DINOv3ViTConfig, DINOv3ViTModel

from softnav.encoders.config import VisualConfig
from softnav.encoders.scene import SceneEncoder
from softnav.encoders.text import default_model_path
from softnav.encoders.visual import VisualStream
from softnav.policy.config import LoRAConfig, ProjectorConfig
from softnav.policy.lm import build_meta_paper_lm, build_tiny_lm, lora_target_regex
from softnav.policy.policy import random_visual_config
from softnav.policy.projector import build_projector
from softnav.policy.selector import TokenSelector

TINY_BASE_VOCAB = 1024  # BaseLMConfig.vocab_size: the tiny LM's vocabulary for parameter counts


def count(module: nn.Module, trainable_only: bool = False) -> int:
    """Parameters of a module, each shared tensor once (tied embeddings count once)."""
    seen: set[int] = set()
    total = 0
    for parameter in module.parameters():
        if id(parameter) in seen or (trainable_only and not parameter.requires_grad):
            continue
        seen.add(id(parameter))
        total += parameter.numel()
    return total


def lora_parameter_count(model: nn.Module, regex: str, r: int) -> int:
    """r·(in + out) summed over the linear layers whose qualified name full-matches `regex`."""
    pattern = re.compile(regex)
    return sum(
        r * (m.in_features + m.out_features)
        for name, m in model.named_modules()
        if isinstance(m, nn.Linear) and pattern.fullmatch(name)
    )


def suffix_regex(names: Iterable[str]) -> str:
    """What PEFT's plain `target_modules=[...]` list matches: any module whose last name is listed."""
    return rf"(?:.*\.)?(?:{'|'.join(sorted(set(names)))})"


def dinov3_vitb16_meta() -> DINOv3ViTModel:
    """DINOv3 ViT-B/16's architecture on the meta device (for the LoRA-count comparison only)."""
    config = DINOv3ViTConfig(
        hidden_size=768, num_hidden_layers=12, num_attention_heads=12, intermediate_size=3072, patch_size=16
    )
    with torch.device("meta"):
        return DINOv3ViTModel(config)


def parameter_counts(
    lm: nn.Module | None = None,
    projector: nn.Module | None = None,
    lora_cfg: LoRAConfig | None = None,
    projector_cfg: ProjectorConfig | None = None,
) -> dict[str, int]:
    """projector, lora, trainable (projector + lora), total (everything); paper preset by default.

    A `lm` that is already a PeftModel is counted as it is; otherwise LoRA is counted from
    `lora_cfg` without modifying the model. Extra keys: language_model, vision_tower (0 when
    absent), lora_suffix_match (plain name matching over the LM, vision tower included),
    lora_suffix_match_with_dinov3 (that plus a DINOv3 ViT-B/16 backbone).
    """
    lora_cfg = lora_cfg or LoRAConfig()
    if lm is None:
        lm = build_meta_paper_lm()
    if projector is None:
        with torch.device("meta"):
            projector = build_projector(projector_cfg or ProjectorConfig())
    base = lm.get_base_model() if isinstance(lm, PeftModel) else lm
    if isinstance(lm, PeftModel):
        lora = sum(p.numel() for n, p in lm.named_parameters() if "lora_" in n)
        base_total = count(lm) - lora
    else:
        lora = lora_parameter_count(base, lora_target_regex(base, lora_cfg.target_modules), lora_cfg.r)
        base_total = count(base)
    visual = getattr(getattr(base, "model", None), "visual", None)
    n_projector = count(projector)
    suffix = lora_parameter_count(base, suffix_regex(lora_cfg.target_modules), lora_cfg.r)
    dinov3 = lora_parameter_count(dinov3_vitb16_meta(), suffix_regex(lora_cfg.target_modules), lora_cfg.r)
    return {
        "projector": n_projector,
        "lora": lora,
        "trainable": n_projector + lora,
        "total": base_total + n_projector + lora,
        "language_model": base_total - (count(visual) if visual is not None else 0),
        "vision_tower": count(visual) if visual is not None else 0,
        "lora_suffix_match": suffix,
        "lora_suffix_match_with_dinov3": suffix + dinov3,
    }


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
            raise ValueError(f"LM preset {cfg.lm.preset!r} is unknown; expected 'tiny' or 'qwen2_5_vl_3b'")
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
