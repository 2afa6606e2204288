"""Projector alignment before SFT (LLaVA's stage 1), an option of the tiny preset: teach the LM to
read a soft token's episode-frame coordinate before it learns which entity to choose.

SFT alone gives one coordinate label per decision (1,200 in the paper's recipe), and the LM must
learn from those both to choose the teacher's entity and to write that entity's coordinate out of
an embedding. Alignment turns every entity of the same training decisions into its own example: a
prompt that shows that one token alone (no visual memory), whose answer is its coordinate, the
format SFT answers in. About 30 entities per decision give some 30 times more read-out examples
from the same homes, with no new data. It trains the same parts (projector and LoRA) with the
same trainer; SFT then starts from its weights (`SFTConfig.init_from`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from softnav.teacher.sft_samples import SFTSample, load_sft_samples
from softnav.train.config import SFTConfig
from softnav.train.holdout import split_by_scene
from softnav.types import SceneTokens

if TYPE_CHECKING:
    from softnav.train.sft import SFTResult

ALIGN_DIR = "align"  # under the SFT output directory
HELD_OUT_SINGLES = 200  # single-entity examples of the held-out homes that score stage 1


def one_entity(sample: SFTSample, index: int) -> SFTSample:
    """The sample's prompt with only entity `index` in the scene and its coordinate as the answer."""
    scene = sample.scene
    row = slice(index, index + 1)
    tokens = SceneTokens(
        embeddings=np.asarray(scene.embeddings)[row],
        kinds=np.asarray(scene.kinds)[row],
        positions=np.asarray(scene.positions)[row],
        entity_ids=np.asarray(scene.entity_ids)[row],
        scores=None if scene.scores is None else np.asarray(scene.scores)[row],
    )
    return dataclasses.replace(
        sample, scene=tokens, target_position=np.asarray(scene.positions[index], dtype=np.float64),
        target_kind=int(scene.kinds[index]), target_index=0, visual=None, target_label="",
        extra={**sample.extra, "aligned_entity": int(index)},
    )  # fmt: skip


def alignment_samples(samples: Sequence[SFTSample], n: int, seed: int) -> list[SFTSample]:
    """`n` single-entity examples drawn without replacement from every entity of `samples` (with
    replacement only when they hold fewer than `n` entities)."""
    pairs = [(i, j) for i, s in enumerate(samples) for j in range(len(s.scene.kinds))]
    if not pairs:
        raise ValueError("no entities to align on: every sample's scene is empty")
    rng = np.random.default_rng([seed, 11])
    picks = rng.choice(len(pairs), size=n, replace=n > len(pairs))
    return [one_entity(samples[pairs[k][0]], pairs[k][1]) for k in picks]


def alignment_config(cfg: SFTConfig) -> SFTConfig:
    """Stage 1's recipe: one pass over `align_samples` examples at the SFT learning rates."""
    return dataclasses.replace(cfg, epochs=1, max_steps=0, align_samples=0, init_from="")


def train_with_alignment(
    samples: str | Path | Sequence[SFTSample],
    out_dir: str | Path,
    cfg: SFTConfig,
    held_out: Sequence[SFTSample] | None = None,
    **kwargs: Any,
) -> tuple[SFTResult, SFTResult | None]:
    """Alignment into OUT/align/ (when `cfg.align_samples` > 0), then SFT into OUT initialised from
    it; each stage resumes from its own checkpoints. Without `held_out` the samples are split by
    scene as `train_sft` splits them, and alignment sees only the training homes.
    Returns (SFT result, alignment result or None)."""
    from softnav.train.sft import train_sft

    if cfg.align_samples <= 0:
        return train_sft(samples, out_dir, cfg, held_out=held_out, **kwargs), None
    out = Path(out_dir)
    all_samples = load_sft_samples(samples) if isinstance(samples, (str, Path)) else list(samples)
    if held_out is None:
        train, held_out = split_by_scene(all_samples, cfg.val_fraction, cfg.seed)
    else:
        train = all_samples
    examples = alignment_samples(train, cfg.align_samples, cfg.seed)
    # stage 1's own read-out: single-entity examples of the held-out homes, scored as SFT scores its
    # decisions (whether the LM writes one token's coordinate before it has to choose among tokens)
    entities = sum(len(s.scene.kinds) for s in held_out)
    scored = entities > 0 and kwargs.get("evaluate", True)
    singles = alignment_samples(held_out, min(HELD_OUT_SINGLES, entities), cfg.seed + 1) if scored else []
    aligned = train_sft(examples, out / ALIGN_DIR, alignment_config(cfg), held_out=singles, evaluate=bool(singles),
                        resume=kwargs.get("resume", True))  # fmt: skip
    cfg = dataclasses.replace(cfg, init_from=str((out / ALIGN_DIR / "final").resolve()))
    return train_sft(train, out, cfg, held_out=held_out, **kwargs), aligned
