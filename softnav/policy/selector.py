"""Optional instruction-conditioned top-K token selector (paper §IV-C, Table VI).

The instruction embedding attends over the entity embeddings (multi-head scaled dot product);
each entity's score is its attention logit averaged over heads. The K highest-scoring entities
are kept, in their original order (frontiers stay before objects), before projection.

A hard top-K passes no gradient to the scores, so the kept embeddings are multiplied by a gate:
- ``straight_through``: gate = 1 + σ(s) - stop_grad(σ(s)). The forward values are exactly the
  inputs; the backward pass gives the scores the gradient of a soft sigmoid weighting.
- ``weight``: gate = σ(s). The forward values are scaled, so the LM sees the selector's belief.
Entities not kept get no gradient in either mode (the paper's suspected limitation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from softnav.policy.config import SelectorConfig
from softnav.types import SceneTokens

GRADIENT_MODES = ("straight_through", "weight")


@dataclass
class Selection:
    indices: torch.Tensor  # (K,) long, ascending
    gated: torch.Tensor  # (K, D) kept embeddings times their gate
    scores: torch.Tensor  # (N,) every entity's score


class TokenSelector(nn.Module):
    """Cross-attention scores between one instruction and N entities, then a hard top-K."""

    def __init__(self, entity_dim: int, instruction_dim: int, cfg: SelectorConfig) -> None:
        super().__init__()
        if cfg.k < 1:
            raise ValueError(f"selector k must be >= 1, got {cfg.k}")
        if cfg.hidden_dim % cfg.num_heads:
            raise ValueError(f"selector hidden_dim {cfg.hidden_dim} is not divisible by num_heads {cfg.num_heads}")
        if cfg.gradient not in GRADIENT_MODES:
            raise ValueError(f"selector gradient {cfg.gradient!r} is unknown; expected one of {GRADIENT_MODES}")
        self.cfg = cfg
        self.entity_dim = entity_dim
        self.instruction_dim = instruction_dim
        self.query = nn.Linear(instruction_dim, cfg.hidden_dim)
        self.key = nn.Linear(entity_dim, cfg.hidden_dim)

    def scores(self, entities: torch.Tensor, instruction: torch.Tensor) -> torch.Tensor:
        """(N,) head-averaged attention logits of the instruction over the entities."""
        if entities.ndim != 2 or entities.shape[-1] != self.entity_dim:
            raise ValueError(f"entities must be (N, {self.entity_dim}), got {tuple(entities.shape)}")
        if instruction.reshape(-1).shape[0] != self.instruction_dim:
            raise ValueError(f"instruction must hold {self.instruction_dim} values, got {tuple(instruction.shape)}")
        heads, width = self.cfg.num_heads, self.cfg.hidden_dim // self.cfg.num_heads
        q = self.query(instruction.reshape(1, -1).to(self.query.weight.dtype)).view(heads, width)
        k = self.key(entities.to(self.key.weight.dtype)).view(-1, heads, width)
        return torch.einsum("hd,nhd->nh", q, k).mean(dim=-1) / math.sqrt(width)

    def forward(self, entities: torch.Tensor, instruction: torch.Tensor) -> Selection:
        scores = self.scores(entities, instruction)
        k = min(self.cfg.k, int(entities.shape[0]))
        indices = torch.sort(torch.topk(scores, k).indices).values if k else scores.new_zeros(0, dtype=torch.long)
        soft = torch.sigmoid(scores[indices])
        gate = 1.0 + soft - soft.detach() if self.cfg.gradient == "straight_through" else soft
        gated = entities[indices] * gate.unsqueeze(-1).to(entities.dtype)
        return Selection(indices, gated, scores)


def select_scene_tokens(scene: SceneTokens, selector: TokenSelector, instruction: torch.Tensor) -> SceneTokens:
    """The kept entities as a new SceneTokens whose embeddings carry the selector's gradient."""
    embeddings = (
        torch.as_tensor(scene.embeddings) if not isinstance(scene.embeddings, torch.Tensor) else scene.embeddings
    )
    selection = selector(embeddings.float(), instruction)
    keep = selection.indices.cpu().numpy()
    return SceneTokens(
        embeddings=selection.gated,
        kinds=scene.kinds[keep],
        positions=scene.positions[keep],
        entity_ids=scene.entity_ids[keep],
        scores=None if scene.scores is None else scene.scores[keep],
    )
