"""Building the SoftNav-family agents of `softnav eval` and the report from checkpoint directories.

A checkpoint directory is what `SoftNavPolicy.from_checkpoint` reads (encoder/, policy/, optional
visual/ and base_lm/); `link_parts` (in `policy.policy`) makes one for a trained variant. With
`eval.scene_encoder` another scene encoder (a task's) replaces the checkpoint's encoder/.
"""

from __future__ import annotations

from typing import Any

import torch

from softnav.evaluate.variants import SOFTNAV, Variant, variant
from softnav.policy.agents import load_image_goal_map, resolve_encoder_dir
from softnav.policy.policy import SoftNavPolicy
from softnav.policy.softnav_agent import AgentSetupError, SoftNavAgent


def check_variant(v: Variant, policy: SoftNavPolicy) -> None:
    """The loaded policy is the one the variant's name promises (selector or none, and its K)."""
    selector = policy.selector
    if v.selector_k is None and selector is not None:
        raise AgentSetupError(
            f"agent {v.name!r} is the model without a token selector, but the checkpoint's policy has one"
            f" (k={selector.cfg.k}); use softnav-select-{selector.cfg.k}"
        )
    if v.selector_k is not None:
        if selector is None:
            raise AgentSetupError(f"agent {v.name!r} needs a policy trained with the token selector; this one has none")
        if selector.cfg.k != v.selector_k:
            raise AgentSetupError(
                f"agent {v.name!r} keeps {v.selector_k} tokens but the checkpoint's selector keeps {selector.cfg.k}"
            )


def build_softnav_agent(name: str, cfg: Any, checkpoint: str, device: str | None = None) -> SoftNavAgent:
    """A SoftNav-family agent from a checkpoint directory."""
    try:
        v = variant(name)
    except KeyError as err:
        raise AgentSetupError(str(err.args[0])) from None
    if v.family != SOFTNAV or v.interface is None:
        raise AgentSetupError(f"agent {name!r} is not a SoftNav variant")
    dev = device or ("cuda" if torch.cuda.is_available() else "cpu")
    # `eval.scene_encoder`: task-specific encoder weights under the checkpoint's projector, LoRA and LM
    encoder = cfg.eval.scene_encoder or None
    try:
        encoder_dir = resolve_encoder_dir(encoder, "eval.scene_encoder") if encoder else None
    except FileNotFoundError as err:
        raise AgentSetupError(str(err)) from None
    policy = SoftNavPolicy.from_checkpoint(
        checkpoint, cfg, zero_shot=not v.trained, device=dev, encoder_dir=encoder_dir
    )
    check_variant(v, policy)
    image_goals = None
    if cfg.eval.image_goals == "visual":  # the scene encoder reads image goals from their image
        try:
            image_goals = load_image_goal_map(encoder or checkpoint)
        except (FileNotFoundError, ValueError) as err:
            raise AgentSetupError(f"eval.image_goals=visual: {err}") from None
    return SoftNavAgent(policy, cfg, v.interface, name=name, image_goals=image_goals)
