"""SFT samples as LM batches: held-out split by scene, seeded epoch order, prompt building, collation.

A sample becomes one `policy.prompts.build_inputs` prompt for the configured interface (``soft``
injects the scene embeddings through the projector; ``text-hint`` / ``rich-text`` write the
entities as text and inject only the visual memory). The label is the sample's `target_label`,
re-parsed so the LM is trained on exactly what `format_coordinate` writes. With the token
selector on, selection happens while the batch is built so that its gate carries gradient.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
from transformers import PreTrainedTokenizerBase

from softnav.policy.config import PromptConfig
from softnav.policy.injection import PromptBatch, collate
from softnav.policy.prompts import PromptInputs, build_inputs, special_ids
from softnav.policy.selector import TokenSelector, select_scene_tokens
from softnav.teacher.sft_samples import SFTSample
from softnav.types import FRONTIER, SceneTokens

InstructionEncoder = Callable[[list[str]], torch.Tensor]


def lm_decisions(samples: Sequence[SFTSample], frontier_targets: bool) -> list[SFTSample]:
    """The samples whose decision the LM makes: all of them, or with `frontier_targets`
    (`decision.encoder_stop`) those where the teacher chose a frontier; where it chose an object the
    encoder's stop rule decides instead of the LM."""
    if not frontier_targets:
        return list(samples)
    return [s for s in samples if s.target_kind == FRONTIER]


def epoch_order(n: int, epoch: int, seed: int) -> np.ndarray:
    """The sample order of one epoch: a permutation fixed by (seed, epoch), so a resume can rebuild it."""
    return np.random.default_rng([seed, epoch]).permutation(n)


def sorted_within_steps(order: np.ndarray, lengths: np.ndarray, step_samples: int) -> np.ndarray:
    """`order` with each optimizer step's window of `step_samples` samples sorted by prompt length.

    Every step keeps exactly its samples; only their split into micro-batches changes, so that each
    micro-batch pads to a length near its own samples' (`sft.sort_micro_batches`). The sort is
    stable, so equal lengths keep the epoch's random order.
    """
    if step_samples < 1:
        raise ValueError(f"step_samples must be >= 1, got {step_samples}")
    if len(lengths) < (int(order.max()) + 1 if len(order) else 0):
        raise ValueError(f"lengths has {len(lengths)} entries but the order indexes sample {int(order.max())}")
    out = order.copy()
    for lo in range(0, len(order), step_samples):
        window = order[lo : lo + step_samples]
        out[lo : lo + step_samples] = window[np.argsort(lengths[window], kind="stable")]
    return out


def visual_tensor(sample: SFTSample) -> torch.Tensor | None:
    """The stored float16 visual memory as float32 (the LM's injection casts it to its own dtype)."""
    return None if sample.visual is None else torch.as_tensor(np.asarray(sample.visual, dtype=np.float32))


def sample_to_inputs(
    sample: SFTSample,
    tokenizer: PreTrainedTokenizerBase,
    cfg: PromptConfig,
    *,
    scene: SceneTokens | None = None,
    with_target: bool = True,
) -> PromptInputs:
    """One sample's prompt (and label when `with_target`); `scene` replaces the stored one (selector)."""
    return build_inputs(
        tokenizer,
        cfg,
        sample.scene if scene is None else scene,
        instruction=sample.instruction,
        agent_pose=sample.agent,
        frame=sample.frame,
        visual=visual_tensor(sample),
        target_xy=sample.target_xy if with_target else None,
    )


def prompt_lengths(samples: Sequence[SFTSample], tokenizer: PreTrainedTokenizerBase, cfg: PromptConfig) -> np.ndarray:
    """Each sample's prompt length in tokens, its answer included, as `sample_to_inputs` builds it
    (before any token selection: with the selector on it ranks the samples, it does not size them)."""
    return np.array([int(sample_to_inputs(s, tokenizer, cfg).input_ids.shape[0]) for s in samples], dtype=np.int64)


def padding_share(lengths: np.ndarray, batch_size: int) -> float:
    """Pad tokens over all tokens when `lengths` are cut into consecutive batches of `batch_size`
    (a short last batch is left out), each padded to its longest: what a micro-batch order costs."""
    full = len(lengths) // batch_size * batch_size
    batches = np.asarray(lengths[:full]).reshape(-1, batch_size)
    padded = float(batches.max(axis=1).sum() * batch_size)
    return 1.0 - float(batches.sum()) / padded


class SFTCollator:
    """Samples -> one padded `PromptBatch` for the configured interface."""

    def __init__(
        self,
        tokenizer: PreTrainedTokenizerBase,
        cfg: PromptConfig,
        *,
        padding_side: str = "right",
        with_target: bool = True,
        instruction_encoder: InstructionEncoder | None = None,
    ) -> None:
        self.tokenizer = tokenizer
        self.cfg = cfg
        self.ids = special_ids(tokenizer, cfg)
        self.padding_side = padding_side
        self.with_target = with_target
        self.instruction_encoder = instruction_encoder

    def instruction_embeddings(self, samples: Sequence[SFTSample]) -> list[torch.Tensor]:
        """Stored instruction embeddings, or the encoder's where a sample has none."""
        missing = [s.instruction for s in samples if s.instruction_embedding is None]
        if missing and self.instruction_encoder is None:
            raise ValueError(
                f"the token selector needs instruction embeddings but {len(missing)} sample(s) carry none and no"
                " instruction_encoder was given (e.g. softnav.encoders.text.TextEncoder().encode)"
            )
        encoded = iter(self.instruction_encoder(missing)) if missing else iter(())
        out = []
        for s in samples:
            vector = next(encoded) if s.instruction_embedding is None else torch.as_tensor(s.instruction_embedding)
            out.append(torch.as_tensor(vector, dtype=torch.float32).reshape(-1))
        return out

    def inputs(self, samples: Sequence[SFTSample], selector: TokenSelector | None = None) -> list[PromptInputs]:
        if not samples:
            raise ValueError("cannot build a batch from no samples")
        if selector is None:
            return [sample_to_inputs(s, self.tokenizer, self.cfg, with_target=self.with_target) for s in samples]
        device = selector.query.weight.device
        out = []
        for sample, instruction in zip(samples, self.instruction_embeddings(samples), strict=True):
            scene = sample.scene
            tensor_scene = SceneTokens(
                embeddings=torch.as_tensor(np.asarray(scene.embeddings, dtype=np.float32), device=device),
                kinds=np.asarray(scene.kinds),
                positions=np.asarray(scene.positions),
                entity_ids=np.asarray(scene.entity_ids),
                scores=None if scene.scores is None else np.asarray(scene.scores),
            )
            selected = select_scene_tokens(tensor_scene, selector, instruction.to(device))
            out.append(sample_to_inputs(sample, self.tokenizer, self.cfg, scene=selected, with_target=self.with_target))
        return out

    def __call__(self, samples: Sequence[SFTSample], selector: TokenSelector | None = None) -> PromptBatch:
        return collate(self.inputs(samples, selector), self.ids.pad, self.padding_side)
