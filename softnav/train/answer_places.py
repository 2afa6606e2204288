"""Where an LM's answer loss sits: the teacher-forced loss of each token of "x, y" by its place.

An answer such as "-3.2, 10.5" plus the delimiter is about ten tokens, and one number says little
about which of them the LM has not learned. Each label token is given the place of its first
character in `format_coordinate`'s text: `sign`, `tens` (every digit left of the units), `units`,
`tenths`, or `format` (the dot, ", " and the delimiter, which the grammar forces). A uniform guess
among ten digits costs ln 10 = 2.30 nats: a place at that loss carries nothing the LM could read,
so the loss by place says whether the LM reads a token's position coarsely (units learned, tenths
not) or not at all.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.nn.functional as F

from softnav.geometry import format_coordinate
from softnav.policy.lm import lm_forward
from softnav.policy.prompts import IGNORE_INDEX

if TYPE_CHECKING:
    from softnav.policy.policy import SoftNavPolicy

PLACES = ("sign", "tens", "units", "tenths", "format")


def character_places(text: str) -> list[str]:
    """The place of every character of a coordinate text ("-3.2, 10.5")."""
    places = ["format"] * len(text)
    start = 0
    for number in text.split(", "):
        dot = number.find(".")
        for offset, char in enumerate(number):
            at = start + offset
            if char == "-":
                places[at] = "sign"
            elif char.isdigit():
                if dot < 0 or offset < dot - 1:
                    places[at] = "tens"
                elif offset == dot - 1:
                    places[at] = "units"
                else:
                    places[at] = "tenths"
        start += len(number) + 2
    return places


def token_places(pieces: Sequence[str], text: str) -> list[str]:
    """The place of each token of `text` (its decoded `pieces`, in order; a trailing piece past the
    text, the delimiter, is `format`): the place of the token's first non-space character."""
    places = character_places(text)
    out, at = [], 0
    for piece in pieces:
        span = range(at, min(at + len(piece), len(text)))
        chars = [i for i in span if not text[i].isspace()]
        out.append(places[chars[0]] if chars else "format")
        at += len(piece)
    return out


@torch.no_grad()
def loss_by_place(module: SoftNavPolicy, samples: Sequence[Any], batch_size: int) -> dict[str, float | None]:
    """Mean teacher-forced loss (nats) of the label tokens at each place, over `samples`."""
    if module.batcher is None:
        raise RuntimeError("loss_by_place needs a policy with a batcher (built by build_policy)")
    losses: dict[str, list[float]] = {place: [] for place in PLACES}
    for start in range(0, len(samples), batch_size):
        chunk = list(samples[start : start + batch_size])
        batch = module.batcher(chunk, module.selector).to(module.lm.device)
        logits = lm_forward(module.lm, module.embed(batch), batch.attention_mask).logits[:, :-1].float()
        target = batch.labels[:, 1:]
        for row, sample in enumerate(chunk):
            where = (target[row] != IGNORE_INDEX).nonzero().flatten()
            ids = target[row, where]
            token_loss = F.cross_entropy(logits[row, where], ids, reduction="none").tolist()
            pieces = [module.tokenizer.decode([int(i)]) for i in ids]
            text = format_coordinate(*(float(v) for v in sample.target_xy))  # the label, as the collator writes it
            for place, value in zip(token_places(pieces, text), token_loss, strict=True):
                losses[place].append(value)
    return {place: float(np.mean(v)) if v else None for place, v in losses.items()}
