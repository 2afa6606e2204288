"""Loading trained agents from checkpoint directories, for `softnav eval` and the report.

A checkpoint directory holds what one agent needs::

    DIR/encoder/   the frozen scene encoder (SceneEncoder.save_pretrained)
    DIR/policy/    the SFT output (softnav.train.sft: LoRA, projector, selector, tokenizer), or policy/final/
    DIR/visual/    optional: a saved visual stream (else rebuilt from `visual`'s seed)
    DIR/base_lm/   optional: the base LM, for the zero-shot agents

It lives in `evaluate` because it reads the trainer's output format (`softnav.train`), which
`policy` must not import (docs/architecture.md §2).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from torch import nn
from transformers import PreTrainedTokenizerBase

from softnav._configbase import from_dict
from softnav.encoders.scene import SceneEncoder
from softnav.encoders.visual import VisualStream
from softnav.policy.components import ComponentError, PolicyComponents, _check_widths
from softnav.policy.softnav_agent import VARIANTS, AgentSetupError, SoftNavAgent, check_variant
from softnav.train.config import SFTConfig
from softnav.train.sft import POLICY_CONFIG, load_base_lm, load_policy, load_selector


def link_parts(root: Path, encoder_dir: Path, base_lm_dir: Path | None) -> Path:
    """Make `root` a checkpoint directory whose encoder/ and base_lm/ point (relative links) at
    the shared frozen parts, so that five variants do not hold five copies; returns `root`."""
    root.mkdir(parents=True, exist_ok=True)
    for name, target in (("encoder", encoder_dir), ("base_lm", base_lm_dir)):
        link = root / name
        if target is not None and target.exists() and not link.exists():
            link.symlink_to(os.path.relpath(target, root))
    return root


def policy_directory(checkpoint_dir: str | Path) -> Path | None:
    """Where the trained policy of a checkpoint lies (`policy/` or `policy/final/`), or None."""
    root = Path(checkpoint_dir) / "policy"
    for candidate in (root, root / "final"):
        if (candidate / POLICY_CONFIG).is_file():
            return candidate
    return None


def _load_base_lm(checkpoint: Path, cfg: Any, policy_dir: Path | None) -> tuple[nn.Module, PreTrainedTokenizerBase]:
    """The base LM without LoRA: DIR/base_lm, else the policy's own base, else `lm.path`."""
    if (checkpoint / "base_lm" / "config.json").is_file():
        sft = SFTConfig(base_lm=str(checkpoint / "base_lm"), lm=cfg.lm)
    elif policy_dir is not None:
        path = policy_dir / POLICY_CONFIG
        sft = from_dict(SFTConfig, json.loads(path.read_text()), str(path))
    elif cfg.lm.preset == "qwen2_5_vl_3b" and cfg.lm.path:
        sft = SFTConfig(base_lm=cfg.lm.path, lm=cfg.lm)
    else:
        raise ComponentError(
            f"{checkpoint} holds no base LM for a zero-shot agent: expected base_lm/ (train_base_lm output),"
            " a policy/ directory, or lm.path set for the paper preset"
        )
    return load_base_lm(sft)


def load_components(
    checkpoint_dir: str | Path,
    cfg: Any,
    *,
    zero_shot: bool = False,
    device: str | torch.device = "cpu",
) -> PolicyComponents:
    """The frozen parts of a trained agent (layout in the module docstring).

    `zero_shot=True` loads the base LM without LoRA, projector or selector (Text-Hint, Rich-Text).
    """
    root = Path(checkpoint_dir)
    if not root.is_dir():
        raise ComponentError(f"checkpoint {root} is not a directory")
    if not (root / "encoder").is_dir():
        raise ComponentError(f"checkpoint {root} has no encoder/ directory (SceneEncoder.save_pretrained output)")
    dev = torch.device(device)
    scene_encoder = SceneEncoder.from_pretrained(root / "encoder").to(dev)
    visual = VisualStream.from_pretrained(root / "visual") if (root / "visual").is_dir() else VisualStream(cfg.visual)
    policy_dir = policy_directory(root)
    if zero_shot:
        lm, tokenizer = _load_base_lm(root, cfg, policy_dir)
        projector = selector = None
        prompt, trained = cfg.prompt, None
    else:
        if policy_dir is None:
            raise ComponentError(
                f"checkpoint {root} has no trained policy: expected policy/policy_config.json or"
                " policy/final/policy_config.json (softnav.train.sft output)"
            )
        lm, projector, tokenizer, sft_cfg = load_policy(policy_dir)
        selector = load_selector(policy_dir)
        prompt, trained = sft_cfg.prompt, sft_cfg.prompt.interface
    _check_widths(scene_encoder, visual, projector, selector, lm, root)
    return PolicyComponents(
        visual=visual.to(dev),
        scene_encoder=scene_encoder,
        projector=None if projector is None else projector.to(dev),
        selector=None if selector is None else selector.to(dev),
        lm=lm.to(dev),
        tokenizer=tokenizer,
        prompt=prompt,
        trained_interface=trained,
        device=dev,
    ).freeze()


def build_softnav_agent(name: str, cfg: Any, checkpoint: str, device: str | None = None) -> SoftNavAgent:
    """A SoftNav-family agent from a checkpoint directory (layout in `policy.components`)."""
    if name not in VARIANTS:
        raise AgentSetupError(f"unknown SoftNav variant {name!r}; expected one of {', '.join(VARIANTS)}")
    variant = VARIANTS[name]
    dev = device or ("cuda" if torch.cuda.is_available() else "cpu")
    components = load_components(checkpoint, cfg, zero_shot=variant.zero_shot, device=dev)
    check_variant(name, components)
    return SoftNavAgent(components, cfg, variant.interface, name=name)
