"""Batched collation and soft-token injection at the embedding level (HF LLaVA / Qwen2.5-VL style).

Every placeholder position of a padded batch is filled, in row-major order, from one matrix of
vectors: sample 0's visual memory, then its projected scene tokens, then sample 1's, and so on.
`embed_with_injection` does it with one ``masked_scatter``: no Python loop over positions.

Padding: ``padding_side="right"`` suits training (labels stay aligned, pads are -100);
``"left"`` is required for batched generation, so every sample's next token is at the last
position. Position ids always count real tokens only (`lm.positions_from_mask`), so both sides
give every token the same rotary position as an unpadded run.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import nn

from softnav.policy.prompts import IGNORE_INDEX, PromptInputs


class InjectionError(ValueError):
    """The placeholders in a batch and the vectors meant for them disagree."""


@dataclass
class PromptBatch:
    """A padded batch and everything needed to build its injected vectors."""

    input_ids: torch.Tensor  # (B, L)
    attention_mask: torch.Tensor  # (B, L)
    labels: torch.Tensor  # (B, L)
    visual: torch.Tensor | None  # (sum T_v, D_lm), samples concatenated
    scene_embeddings: torch.Tensor  # (sum K, D_enc), samples concatenated
    vector_order: torch.Tensor  # (sum T_v + sum K,) index into [visual ; projected scene] per placeholder

    def to(self, device: torch.device | str) -> PromptBatch:
        """The same batch on another device (the vectors follow the projector's device anyway)."""
        return PromptBatch(
            self.input_ids.to(device),
            self.attention_mask.to(device),
            self.labels.to(device),
            None if self.visual is None else self.visual.to(device),
            self.scene_embeddings.to(device),
            self.vector_order.to(device),
        )

    def vectors(self, projector: Callable[[torch.Tensor], torch.Tensor] | None) -> torch.Tensor:
        """[visual ; projector(scene)] rearranged into placeholder order (sample by sample)."""
        parts = [] if self.visual is None else [self.visual]
        if self.scene_embeddings.shape[0]:
            if projector is None:
                raise InjectionError("the batch holds scene tokens but no projector was given to embed them")
            parts.append(projector(self.scene_embeddings))
        if not parts:
            return torch.zeros((0, 0))
        if len(parts) == 2 and parts[0].shape[-1] != parts[1].shape[-1]:
            raise InjectionError(
                f"visual memory has width {parts[0].shape[-1]} but projected scene tokens {parts[1].shape[-1]};"
                " both must be at the LM's hidden width"
            )
        pool = (
            torch.cat([p.to(parts[-1].device, parts[-1].dtype) for p in parts], dim=0) if len(parts) == 2 else parts[0]
        )
        return pool[self.vector_order.to(pool.device)]


def collate(samples: Sequence[PromptInputs], pad_id: int, padding_side: str = "right") -> PromptBatch:
    """Pad samples to one length (see the module docstring for which side to use)."""
    if not samples:
        raise ValueError("cannot collate an empty list of samples")
    if padding_side not in ("left", "right"):
        raise ValueError(f"padding_side must be 'left' or 'right', got {padding_side!r}")
    length = max(int(s.input_ids.shape[0]) for s in samples)
    batch = len(samples)
    input_ids = torch.full((batch, length), pad_id, dtype=torch.long)
    attention_mask = torch.zeros((batch, length), dtype=torch.long)
    labels = torch.full((batch, length), IGNORE_INDEX, dtype=torch.long)
    for row, sample in enumerate(samples):
        n = int(sample.input_ids.shape[0])
        span = slice(length - n, length) if padding_side == "left" else slice(0, n)
        input_ids[row, span] = sample.input_ids
        attention_mask[row, span] = sample.attention_mask
        labels[row, span] = sample.labels

    visual_counts = [0 if s.visual is None else int(s.visual.shape[0]) for s in samples]
    scene_counts = [int(s.scene_embeddings.shape[0]) for s in samples]
    visual_parts = [s.visual for s in samples if s.visual is not None and s.visual.shape[0]]
    visual = torch.cat(visual_parts, dim=0) if visual_parts else None
    widths = {int(s.scene_embeddings.shape[-1]) for s in samples if s.scene_embeddings.shape[0]}
    if len(widths) > 1:
        raise InjectionError(f"samples disagree on the scene-embedding width: {sorted(widths)}")
    scene_parts = [s.scene_embeddings for s in samples if s.scene_embeddings.shape[0]]
    scene = torch.cat(scene_parts, dim=0) if scene_parts else torch.zeros((0, 0))

    total_visual = sum(visual_counts)
    order: list[torch.Tensor] = []
    v_start = s_start = 0
    for n_v, n_s in zip(visual_counts, scene_counts, strict=True):
        order.append(torch.arange(v_start, v_start + n_v))
        order.append(torch.arange(total_visual + s_start, total_visual + s_start + n_s))
        v_start, s_start = v_start + n_v, s_start + n_s
    vector_order = torch.cat(order).long()
    return PromptBatch(input_ids, attention_mask, labels, visual, scene, vector_order)


def placeholder_mask(input_ids: torch.Tensor, placeholder_id: int) -> torch.Tensor:
    return input_ids == placeholder_id


def embed_with_injection(
    lm: nn.Module, input_ids: torch.Tensor, vectors: torch.Tensor, *, placeholder_id: int
) -> torch.Tensor:
    """The LM's token embeddings with every placeholder replaced by the next row of `vectors`."""
    embeddings = lm.get_input_embeddings()(input_ids)
    mask = placeholder_mask(input_ids, placeholder_id)
    n_slots = int(mask.sum())
    n_vectors = int(vectors.shape[0]) if vectors.ndim == 2 else -1
    if n_vectors != n_slots:
        raise InjectionError(
            f"the batch has {n_slots} placeholder tokens (id {placeholder_id}) but {n_vectors} vectors"
            f" of shape {tuple(vectors.shape)} to inject; expected a ({n_slots}, {embeddings.shape[-1]}) matrix"
        )
    if n_slots == 0:
        return embeddings
    if vectors.shape[-1] != embeddings.shape[-1]:
        raise InjectionError(
            f"injected vectors have width {vectors.shape[-1]} but the LM's hidden width is {embeddings.shape[-1]}"
        )
    expanded = mask.unsqueeze(-1).expand_as(embeddings)
    return embeddings.masked_scatter(expanded, vectors.to(embeddings.device, embeddings.dtype))
