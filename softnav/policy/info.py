"""Parameter counts of the policy: the paper preset is built on the meta device (no weights, no memory).

The paper quotes ~4M (projector) + ~13M (LoRA). Counting LoRA as r·(in + out) per adapted
linear layer: the projector is 3.97M; LoRA on the language model's q/v/up/down projections only is
9.36M. The ~13M is what plain suffix matching of the same four names gives once it also reaches
the Qwen2.5-VL vision tower's MLPs (+2.41M) and a DINOv3 ViT-B/16 backbone's q/v/up/down
(+1.03M): 12.80M. `parameter_counts` reports those alternatives next to the main figures.
"""

from __future__ import annotations

import re
from collections.abc import Iterable

import torch
from peft import PeftModel
from torch import nn
from transformers import DINOv3ViTConfig, DINOv3ViTModel

from softnav.policy.config import LoRAConfig, ProjectorConfig
from softnav.policy.lm import build_meta_paper_lm, lora_target_regex
from softnav.policy.projector import build_projector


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
