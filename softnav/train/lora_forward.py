"""How a LoRA layer computes its products while it trains: PEFT's adapters, or the merged weight.

PEFT computes a LoRA linear as ``W x + s B (A x')`` (``x'``: LoRA dropout of ``x``), three products
over every position forward and five backward. When the rank is close to the layer's width (the
tiny preset's full-rank LoRA) the adapters cost more than the layer itself, and the same function
is cheaper through the merged weight ``W' = W + s B A``, made once per forward from the current
A and B:

- without dropout, ``W' x``: one product over the positions forward, two backward (the input's
  gradient and ``W'``'s, whose chain rule through ``s B A`` gives A's and B's gradients at the size
  of the weights, not of the positions);
- with dropout, ``W' x' + W (x - x')``: two forward, three backward.

The value and the gradients are those of PEFT's forward (the same dropout mask: the layer's own
dropout module draws it at the same point), to float rounding. `auto` takes, layer by layer and
call by call, whichever computes fewer multiply-adds (`merged_is_cheaper`): the merged weight for
the tiny preset's rank 256 on a 256-wide LM, the adapters for the paper's rank 8 on 2,048 wide
layers. Only training forwards change: in eval mode, or for anything PEFT's forward handles
specially (several or disabled adapters, a LoRA variant such as DoRA, a LoRA bias, per-call
adapter names, weights of different dtypes), the layer runs PEFT's own forward.
"""

from __future__ import annotations

import types
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from softnav.train.config import LORA_FORWARDS


def merged_is_cheaper(in_features: int, out_features: int, rank: int, positions: int, dropout: bool) -> bool:
    """Whether the merged weight takes fewer multiply-adds than the adapters for one forward and
    backward over `positions` positions (input and LoRA gradients; the base weight is frozen)."""
    weight = in_features * out_features
    adapters = positions * (2 * weight + 3 * rank * (in_features + out_features))
    # forming W' (r·in·out) forward, and A's and B's gradients from W''s (2·r·in·out) backward
    merged = positions * (5 if dropout else 3) * weight + 3 * rank * weight
    return merged < adapters


def _plain_lora(module: nn.Module) -> str | None:
    """The one adapter of a LoRA linear that the merged weight can compute, or None."""
    base = getattr(module, "base_layer", None)
    if not isinstance(base, nn.Linear) or module.merged or module.disable_adapters:
        return None
    adapters = [name for name in module.active_adapters if name in module.lora_A]
    if len(adapters) != 1 or getattr(module, "lora_variant", None):
        return None
    name = adapters[0]
    if getattr(module, "use_dora", {}).get(name) or module.lora_B[name].bias is not None:
        return None
    if not (base.weight.dtype == module.lora_A[name].weight.dtype == module.lora_B[name].weight.dtype):
        return None
    return name


def _dropout_of(module: nn.Module, name: str) -> nn.Module | None:
    """The layer's LoRA dropout, or None where it passes its input through (PEFT's Identity, p = 0)."""
    dropout = module.lora_dropout[name]
    passes = isinstance(dropout, nn.Identity) or (isinstance(dropout, nn.Dropout) and dropout.p == 0.0)
    return None if passes else dropout


def _training_forward(self: nn.Module, x: torch.Tensor, *args: Any, **kwargs: Any) -> torch.Tensor:
    """A LoRA linear's forward under `sft.lora_forward` (bound to the layer as its `forward`, so that
    a copied layer computes with its own weights)."""
    name = _plain_lora(self) if self.training and not args and not kwargs else None
    if name is None:
        return type(self).forward(self, x, *args, **kwargs)
    base, lora_a, lora_b = self.base_layer, self.lora_A[name].weight, self.lora_B[name].weight
    dropout = _dropout_of(self, name)
    if self.softnav_lora_forward == "auto" and not merged_is_cheaper(
        base.in_features, base.out_features, lora_a.shape[0], x.numel() // base.in_features, dropout is not None
    ):
        return type(self).forward(self, x, *args, **kwargs)
    merged = torch.addmm(base.weight, lora_b, lora_a, alpha=self.scaling[name])
    if dropout is None:
        return F.linear(x, merged, base.bias)
    dropped = dropout(x)
    return F.linear(dropped, merged, base.bias) + F.linear(x - dropped, base.weight)


def use_lora_forward(model: nn.Module, mode: str) -> int:
    """Make every PEFT LoRA linear of `model` train by `mode` (`LORA_FORWARDS`); returns how many
    layers can take the merged weight. "adapters" leaves PEFT's forward in place."""
    if mode not in LORA_FORWARDS:
        raise ValueError(f"sft.lora_forward {mode!r}: expected one of {', '.join(LORA_FORWARDS)}")
    from peft.tuners.lora.layer import Linear as LoraLinear

    count = 0
    for module in model.modules():
        if type(module) is not LoraLinear:
            continue
        if mode == "adapters":
            module.__dict__.pop("forward", None)  # PEFT's own, also after another mode was set
            continue
        module.softnav_lora_forward = mode
        module.forward = types.MethodType(_training_forward, module)
        count += int(_plain_lora(module) is not None)
    return count
