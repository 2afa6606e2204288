"""One decision's inputs as one token sequence: ``[visual memory ; scene tokens ; text]`` (paper eq. 3).

Every injected vector (a visual-memory token or a projected scene token) has exactly one
placeholder token in the sequence, all with the same id (`PromptConfig.placeholder_token`);
`softnav.policy.injection` replaces them in order. The layout, for ``T_v`` visual tokens and
``K`` kept entities (F frontiers then O objects)::

    <ph> x T_v  <ph> x K            (scene placeholders only for the soft interface)
    Instruction: Find the toilet.
    Visual memory: 240 tokens, oldest frame first.
    Scene tokens: 5 frontiers, then 3 objects.                    (soft)
    Frontiers:\\nfrontier 1: 0.5, 3.2\\n...\\nObjects:\\nobject 1: ... (text-hint, rich-text)
    You are at 0.3, 1.2, heading 30 degrees (0 = start heading, positive = left).
    Coordinates are metres from the start: x to the right, y forward.
    Answer with the coordinate to go to.
    Answer:\\n
    0.5, 3.2<delimiter>                                            (the target, when training)

Interfaces, all from the same `SceneTokens`: ``soft`` injects each entity's embedding;
``text-hint`` writes each entity's episode-frame coordinate with `format_coordinate`;
``rich-text`` adds its distance, egocentric direction (e.g. "ahead-left") and, where the encoder
gave one, its confidence. Labels are -100 everywhere except the target coordinate's tokens and
the delimiter that ends it.

Truncation (`select_entities`): at most `max_entities` entities are shown. Frontiers come first:
if there are more frontiers than the budget, the budget's worth nearest to the agent are kept
and no object; otherwise every frontier is kept and the remaining slots go to the objects
nearest to the agent. Kept entities keep the encoder's order (frontiers first).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from transformers import PreTrainedTokenizerBase

from softnav.geometry import EpisodeFrame, format_coordinate, forward_vector, right_vector, wrap_angle
from softnav.policy.config import PromptConfig
from softnav.types import FRONTIER, OBJECT, Pose, SceneTokens

INTERFACES = ("soft", "text-hint", "rich-text")
IGNORE_INDEX = -100
_DIRECTIONS = ("ahead", "ahead-left", "left", "behind-left", "behind", "behind-right", "right", "ahead-right")


@dataclass(frozen=True)
class SpecialIds:
    placeholder: int
    delimiter: int
    pad: int


def special_ids(tokenizer: PreTrainedTokenizerBase, cfg: PromptConfig) -> SpecialIds:
    """The placeholder, delimiter and pad ids; each must be one token the tokenizer already has."""
    found = {}
    for role, token in (("placeholder", cfg.placeholder_token), ("delimiter", cfg.delimiter_token)):
        ids = tokenizer.encode(token, add_special_tokens=False)
        if len(ids) != 1 or ids[0] == tokenizer.unk_token_id:
            raise ValueError(
                f"{role} token {token!r} is not a single token of this tokenizer (got ids {ids}); build the"
                " tiny tokenizer with it as a special token, or name an existing special token for the paper LM"
            )
        found[role] = ids[0]
    if found["placeholder"] == found["delimiter"]:
        raise ValueError(f"placeholder and delimiter tokens must differ, both are {cfg.placeholder_token!r}")
    pad = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else tokenizer.eos_token_id
    if pad is None:
        raise ValueError("the tokenizer has neither a pad nor an eos token to pad batches with")
    return SpecialIds(found["placeholder"], found["delimiter"], int(pad))


def instruction_for(category: str, cfg: PromptConfig) -> str:
    """The navigation instruction for a goal ("Find the toilet."). A multi-goal task's goal may be a
    description ("the red basket next to the case"), which fills the template without its article,
    or already a sentence (SG3D's accumulated steps, ending in a full stop), which is the instruction
    as it is: the prompt then reads as the task wrote it, not "Find the Find the ...."."""
    text = category.strip()
    if not text:
        raise ValueError("the goal category is empty; expected a name such as 'toilet'")
    if text.endswith((".", "!", "?")):
        return text
    if text.lower().startswith("the "):
        text = text[4:].lstrip()
    return cfg.instruction_template.format(category=text)


def floor_distances(positions: np.ndarray, agent_position: np.ndarray) -> np.ndarray:
    """Distances on the floor plane (world x and z), which is where the agent can move."""
    delta = np.asarray(positions, dtype=np.float64).reshape(-1, 3) - np.asarray(agent_position, dtype=np.float64)
    return np.hypot(delta[:, 0], delta[:, 2])


def select_entities(scene: SceneTokens, agent_position: np.ndarray, budget: int) -> np.ndarray:
    """Indices of the entities shown to the LM under the budget (rule in the module docstring)."""
    if budget < 0:
        raise ValueError(f"max_entities must be >= 0, got {budget}")
    kinds = np.asarray(scene.kinds)
    dist = floor_distances(scene.positions, agent_position)
    frontiers = np.flatnonzero(kinds == FRONTIER)
    objects = np.flatnonzero(kinds == OBJECT)
    kept_f = frontiers[np.argsort(dist[frontiers], kind="stable")[:budget]]
    left = budget - len(kept_f)
    kept_o = objects[np.argsort(dist[objects], kind="stable")[:left]]
    return np.sort(np.concatenate([kept_f, kept_o])).astype(np.int64)


def direction_word(agent: Pose, point: np.ndarray) -> str:
    """Egocentric direction of a world point, one of eight 45-degree sectors ("ahead-left")."""
    delta = np.asarray(point, dtype=np.float64) - agent.xyz
    angle = wrap_angle(math.atan2(-float(delta @ right_vector(agent.yaw)), float(delta @ forward_vector(agent.yaw))))
    sector = math.floor((angle + math.pi / 8.0) / (math.pi / 4.0)) % 8
    return _DIRECTIONS[sector]


def _entity_lines(
    scene: SceneTokens, kept: np.ndarray, agent: Pose, frame: EpisodeFrame, cfg: PromptConfig
) -> list[str]:
    kinds = np.asarray(scene.kinds)[kept]
    positions = np.asarray(scene.positions, dtype=np.float64).reshape(-1, 3)[kept]
    xy = frame.to_episode(positions).reshape(-1, 2)
    dist = floor_distances(positions, agent.xyz)
    scores = None if scene.scores is None else np.asarray(scene.scores, dtype=np.float64)[kept]
    lines: list[str] = []
    for kind, name in ((FRONTIER, "Frontiers"), (OBJECT, "Objects")):
        rows = np.flatnonzero(kinds == kind)
        lines.append(f"{name}:" if len(rows) else f"{name}: none")
        for number, row in enumerate(rows, start=1):
            label = "frontier" if kind == FRONTIER else "object"
            text = f"{label} {number}: {format_coordinate(float(xy[row, 0]), float(xy[row, 1]))}"
            if cfg.interface == "rich-text":
                extras = [f"{dist[row]:.1f} m", direction_word(agent, positions[row])]
                if scores is not None:
                    extras.append(f"confidence {scores[row]:.{cfg.confidence_decimals}f}")
                text += f" ({', '.join(extras)})"
            lines.append(text)
    return lines


@dataclass
class PromptInputs:
    """One sample: token ids, labels, and the vectors its placeholders stand for (in order)."""

    input_ids: torch.Tensor  # (L,) long
    attention_mask: torch.Tensor  # (L,) long
    labels: torch.Tensor  # (L,) long, IGNORE_INDEX except the target and its delimiter
    visual: torch.Tensor | None  # (T_v, D_lm) visual-memory tokens, already at LM width
    scene_embeddings: torch.Tensor  # (K, D_enc) encoder queries to project (K = 0 unless soft)
    kept: np.ndarray  # (K_shown,) indices into the SceneTokens shown to the LM
    prompt_text: str  # the text with placeholders written as the placeholder token (for logs)
    target_text: str = ""

    @property
    def n_placeholders(self) -> int:
        return (0 if self.visual is None else int(self.visual.shape[0])) + int(self.scene_embeddings.shape[0])


def _scene_embeddings(scene: SceneTokens, kept: np.ndarray) -> torch.Tensor:
    emb = scene.embeddings
    if isinstance(emb, torch.Tensor):
        return emb[torch.as_tensor(kept, dtype=torch.long, device=emb.device)]
    return torch.as_tensor(np.asarray(emb, dtype=np.float32)[kept])


def build_inputs(
    tokenizer: PreTrainedTokenizerBase,
    cfg: PromptConfig,
    scene: SceneTokens,
    *,
    instruction: str,
    agent_pose: Pose,
    frame: EpisodeFrame,
    visual: torch.Tensor | None = None,
    target_xy: tuple[float, float] | None = None,
) -> PromptInputs:
    """Token ids, mask, labels and vectors for one decision (layout in the module docstring)."""
    if cfg.interface not in INTERFACES:
        raise ValueError(f"prompt interface {cfg.interface!r} is unknown; expected one of {INTERFACES}")
    if visual is not None and visual.ndim != 2:
        raise ValueError(f"visual memory must be (T_v, D_lm), got shape {tuple(visual.shape)}")
    ids = special_ids(tokenizer, cfg)
    kept = select_entities(scene, agent_pose.xyz, cfg.max_entities)
    kinds = np.asarray(scene.kinds)[kept]
    n_visual = 0 if visual is None else int(visual.shape[0])
    n_scene = len(kept) if cfg.interface == "soft" else 0

    lines = [f"Instruction: {instruction.strip()}"]
    if n_visual:
        lines.append(f"Visual memory: {n_visual} tokens, oldest frame first.")
    if cfg.interface == "soft":
        n_f, n_o = int(np.sum(kinds == FRONTIER)), int(np.sum(kinds == OBJECT))
        lines.append(f"Scene tokens: {n_f} frontiers, then {n_o} objects.")
    else:
        lines.extend(_entity_lines(scene, kept, agent_pose, frame, cfg))
    here = frame.to_episode(agent_pose.xyz)
    heading = math.degrees(frame.heading_to_episode(agent_pose.yaw))
    lines.append(
        f"You are at {format_coordinate(float(here[0]), float(here[1]))}, heading {heading:.0f} degrees"
        " (0 = start heading, positive = left)."
    )
    lines.append("Coordinates are metres from the start: x to the right, y forward.")
    lines.append("Answer with the coordinate to go to.")
    lines.append("Answer:\n")
    text = "\n" + "\n".join(lines) if n_visual + n_scene else "\n".join(lines)

    prompt_ids = [ids.placeholder] * (n_visual + n_scene) + tokenizer.encode(text, add_special_tokens=False)
    if ids.placeholder in prompt_ids[n_visual + n_scene :]:
        raise ValueError(f"the prompt text itself contains the placeholder token {cfg.placeholder_token!r}")
    target_text, target_ids = "", []
    if target_xy is not None:
        target_text = format_coordinate(float(target_xy[0]), float(target_xy[1]))
        target_ids = [*tokenizer.encode(target_text, add_special_tokens=False), ids.delimiter]
    input_ids = torch.tensor(prompt_ids + target_ids, dtype=torch.long)
    labels = torch.tensor([IGNORE_INDEX] * len(prompt_ids) + target_ids, dtype=torch.long)
    scene_emb = _scene_embeddings(scene, kept) if n_scene else torch.zeros((0, _embedding_width(scene)))
    return PromptInputs(
        input_ids=input_ids,
        attention_mask=torch.ones_like(input_ids),
        labels=labels,
        visual=visual,
        scene_embeddings=scene_emb,
        kept=kept,
        prompt_text=cfg.placeholder_token * (n_visual + n_scene) + text,
        target_text=target_text,
    )


def _embedding_width(scene: SceneTokens) -> int:
    shape = getattr(scene.embeddings, "shape", None)
    return int(shape[-1]) if shape is not None and len(shape) == 2 else 0
