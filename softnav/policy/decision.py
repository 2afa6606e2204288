"""From the LM's answer to a target: greedy decoding, optional constrained decoding, snapping.

Decoding is greedy with a KV cache, from ``inputs_embeds``, until the delimiter token or
`max_new_tokens`. With ``constrained=True`` a logits mask driven by `CoordinateGrammar` (a small
state machine over characters, applied to each vocabulary entry's text) lets the LM emit only a
well-formed coordinate (what `geometry.parse_coordinate` accepts) and then the delimiter.
With ``tenths="mean"`` the digit after each number's point is not the LM's most likely one but
the one nearest the mean of its distribution over the ten digits (`TENTHS_RULES`): the greedy
digit of an LM unsure of the tenths is a mode of a flat distribution, up to 0.9 m from where the
mean would put it, and the mean is the estimate of least expected squared error. (Measured on
held-out train homes, it did not help episodes: every preset decodes greedily.)

Snapping (paper §III-D, `snap_to_candidate`): the answer ``c`` (episode frame) goes to the
nearest *eligible* candidate. A frontier ``f`` is eligible when its floor distance from the
agent is at most ``ratio`` times the reference distance ``max(min_k d(f_k, agent), ratio_floor)``
(the paper's guardrail, r = 2; the floor keeps a frontier at the agent's feet from making every
other frontier ineligible). Detected objects are candidates too when `snap_to_objects` is on and
are not subject to the guardrail; choosing one means drive to it and STOP. With
``object_radius`` > 0 an object is a candidate only when the answer lies within that many metres
of it, so an answer that is merely nearer some object than any frontier does not end the
episode there (objects outnumber frontiers, and a weak LM's answer is most often nearest one).
Ties go to frontiers.
No frontier and no eligible object: a rescue decision (``rescue=True``, the agent's own
position) and the caller re-triggers exploration. An unparseable answer falls back to the
frontier nearest the agent (``parse_ok=False``), or to rescue when there is none: a broken
answer is no evidence for stopping at any object.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from transformers import PreTrainedTokenizerBase

from softnav.geometry import CoordinateParseError, EpisodeFrame, parse_coordinate
from softnav.policy.config import TENTHS_RULES, DecisionConfig
from softnav.policy.lm import lean_decode_step, lean_decode_supported, lm_forward, output_cache, positions_from_mask
from softnav.policy.protocol import AgentView, rescue_decision
from softnav.types import FRONTIER, OBJECT, Decision, Frontier, SceneObject

# ----------------------------------------------------------------------------- grammar

_START, _SIGN, _ZERO, _INT1, _INT2, _INT3, _DOT, _FRAC, _COMMA, _ACCEPT = range(10)
_DIGITS = "0123456789"
_ALPHABET = frozenset(_DIGITS + ".,- ")
GrammarState = tuple[int, int]  # (which number: 0 or 1, phase)
# Longest well-formed answer: "-999.9, -999.9" is 14 characters, then the delimiter.
MIN_CONSTRAINED_TOKENS = 15


class CoordinateGrammar:
    """Character automaton for ``-?\\d{1,n}\\.\\d, -?\\d{1,n}\\.\\d`` without leading zeros, where
    n = `integer_digits` (1 to 3; what `geometry.parse_coordinate` accepts is n = 3). A bound below 3
    keeps answers inside the map: with n = 2 the LM cannot name a point 100 m away, and the dot after
    a second digit is forced (no forward with `skip_forced`)."""

    start: GrammarState = (0, _START)

    def __init__(self, integer_digits: int = 3) -> None:
        if isinstance(integer_digits, bool) or integer_digits not in (1, 2, 3):
            raise ValueError(f"integer_digits must be 1, 2 or 3, got {integer_digits!r}")
        self.last_integer_phase = _INT1 + integer_digits - 1

    def step(self, state: GrammarState, char: str) -> GrammarState | None:
        number, phase = state
        digit = char in _DIGITS
        if phase in (_START, _SIGN):
            if char == "-" and phase == _START:
                return (number, _SIGN)
            if digit:
                return (number, _ZERO if char == "0" else _INT1)
        elif phase in (_ZERO, _INT1, _INT2, _INT3):
            if char == ".":
                return (number, _DOT)
            if digit and _INT1 <= phase < self.last_integer_phase:
                return (number, phase + 1)
        elif phase == _DOT:
            if digit:
                return (number, _FRAC) if number == 0 else (number, _ACCEPT)
        elif phase == _FRAC:
            if char == ",":
                return (number, _COMMA)
        elif phase == _COMMA and char == " ":
            return (1, _START)
        return None

    def advance(self, state: GrammarState, text: str) -> GrammarState | None:
        for char in text:
            next_state = self.step(state, char)
            if next_state is None:
                return None
            state = next_state
        return state

    @staticmethod
    def accepting(state: GrammarState) -> bool:
        return state[1] == _ACCEPT


class ConstrainedVocabulary:
    """Which token ids may follow each grammar state, computed once per tokenizer and state."""

    def __init__(
        self, tokenizer: PreTrainedTokenizerBase, delimiter_id: int, vocab_size: int, integer_digits: int = 3
    ) -> None:
        self.grammar = CoordinateGrammar(integer_digits)
        self.delimiter_id = delimiter_id
        self.vocab_size = vocab_size
        n = min(len(tokenizer), vocab_size)
        texts = tokenizer.batch_decode([[i] for i in range(n)], skip_special_tokens=False)
        special = set(tokenizer.all_special_ids)
        self.texts = {
            i: t for i, t in enumerate(texts) if t and i not in special and i != delimiter_id and set(t) <= _ALPHABET
        }
        self._allowed: dict[GrammarState, torch.Tensor] = {}
        self._digit_ids: torch.Tensor | None = None

    def digit_ids(self) -> torch.Tensor:
        """The token of each digit 0-9, in order: the choices of the tenths rule "mean"."""
        if self._digit_ids is None:
            by_text = {t: i for i, t in sorted(self.texts.items(), reverse=True)}  # the lowest id of a text
            missing = [d for d in _DIGITS if d not in by_text]
            if missing:
                raise ValueError(f"decision.tenths 'mean': the tokenizer has no token for the digit(s) {missing}")
            self._digit_ids = torch.tensor([by_text[d] for d in _DIGITS], dtype=torch.long)
        return self._digit_ids

    def tenths_next(self, state: GrammarState | None) -> bool:
        """Whether the next character after `state` is a number's tenths digit."""
        return state is not None and state[1] == _DOT

    def track(self, state: GrammarState | None, token_id: int) -> GrammarState | None:
        """`state` after `token_id`, or None once the text leaves the grammar (free decoding)."""
        if state is None or token_id == self.delimiter_id or token_id not in self.texts:
            return None
        return self.grammar.advance(state, self.texts[token_id])

    def allowed(self, state: GrammarState) -> torch.Tensor:
        if state not in self._allowed:
            if self.grammar.accepting(state):
                ids = [self.delimiter_id]
            else:
                ids = [i for i, t in self.texts.items() if self.grammar.advance(state, t) is not None]
            self._allowed[state] = torch.tensor(sorted(ids), dtype=torch.long)
        return self._allowed[state]

    def forced(self, state: GrammarState) -> int | None:
        """The one token `state` allows, or None where the grammar leaves a choice."""
        allowed = self.allowed(state)
        return int(allowed[0]) if allowed.numel() == 1 else None

    def next_state(self, state: GrammarState, token_id: int) -> GrammarState:
        if token_id == self.delimiter_id:
            return state
        next_state = self.grammar.advance(state, self.texts.get(token_id, "\x00"))
        if next_state is None:
            raise RuntimeError(f"constrained decoding emitted token {token_id} the grammar forbids in state {state}")
        return next_state


_VOCAB_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def constrained_vocabulary(
    tokenizer: PreTrainedTokenizerBase, delimiter_id: int, vocab_size: int, integer_digits: int = 3
) -> ConstrainedVocabulary:
    """One `ConstrainedVocabulary` per live tokenizer (decoding a 150k vocabulary once is enough)."""
    per_tokenizer = _VOCAB_CACHE.setdefault(tokenizer, {})
    key = (delimiter_id, vocab_size, integer_digits)
    if key not in per_tokenizer:
        per_tokenizer[key] = ConstrainedVocabulary(tokenizer, delimiter_id, vocab_size, integer_digits)
    return per_tokenizer[key]


# ----------------------------------------------------------------------------- generation


@dataclass
class Generation:
    """Greedy answers of a batch: text before the delimiter, the raw ids, and whether it ended."""

    texts: list[str]
    token_ids: list[list[int]]
    finished: list[bool]


@torch.no_grad()
def generate_from_embeds(
    lm: nn.Module,
    inputs_embeds: torch.Tensor,
    attention_mask: torch.Tensor,
    *,
    tokenizer: PreTrainedTokenizerBase,
    delimiter_id: int,
    pad_id: int,
    max_new_tokens: int = 16,
    constrained: bool = False,
    skip_forced: bool = True,
    prefill_dtype: torch.dtype | None = None,
    lean: bool = True,
    integer_digits: int = 3,
    tenths: str = "argmax",
) -> Generation:
    """Greedy decoding with a KV cache from a left-padded batch of embeddings.

    `integer_digits` (constrained): at most that many digits before each number's point
    (`CoordinateGrammar`; the agent passes `decision.integer_digits`).

    With `skip_forced` (and `constrained`), a token the grammar makes the only legal one (the
    comma and space between the numbers, the delimiter after the last digit, the dot after
    "0") is appended without a forward: its logits would choose nothing. It enters the cache
    with the next real step, which then runs over two or three new positions at once; a row
    with fewer new tokens than another is left-padded inside that step (masked, so the cache has
    holes the mask hides). The tokens are those of one forward per token; only the number of
    forwards changes. No forward runs after the last token.

    `prefill_dtype` (e.g. bf16): the prefill runs under autocast in it when it differs from the
    LM's weights; the decoding steps run in the weights' dtype (see `softnav_agent` for why).

    `lean` (where `lm.lean_decode_supported`): the decoding steps run `lm.lean_decode_step`, the
    LM's own operations without the per-call framework around them; the same logits, bit for bit.

    `tenths` (`TENTHS_RULES`): "mean" writes, where the answer so far ends in a number's point and
    the LM's choice is a digit, the digit nearest the mean of the LM's distribution over the ten
    digits instead. Only that digit changes: an answer parses exactly when it would under "argmax".
    """
    if inputs_embeds.ndim != 3 or attention_mask.shape != inputs_embeds.shape[:2]:
        raise ValueError(
            f"expected inputs_embeds (B, L, D) and attention_mask (B, L), got {tuple(inputs_embeds.shape)}"
            f" and {tuple(attention_mask.shape)}"
        )
    if not bool(attention_mask[:, -1].all()):
        raise ValueError("generation needs a left-padded batch (collate with padding_side='left')")
    if max_new_tokens < 1:
        raise ValueError(f"max_new_tokens must be >= 1, got {max_new_tokens}")
    if tenths not in TENTHS_RULES:
        raise ValueError(f"tenths {tenths!r}: expected one of {', '.join(TENTHS_RULES)}")
    if constrained and max_new_tokens < MIN_CONSTRAINED_TOKENS:
        raise ValueError(
            f"constrained decoding needs max_new_tokens >= {MIN_CONSTRAINED_TOKENS} to always finish a"
            f" coordinate, got {max_new_tokens}"
        )
    batch = inputs_embeds.shape[0]
    device = inputs_embeds.device
    embed = lm.get_input_embeddings()
    vocab = None
    states: list[GrammarState] = [CoordinateGrammar.start] * batch
    mask = attention_mask.long()
    positions = positions_from_mask(mask)
    next_position = positions[:, -1] + 1
    weights = embed.weight.dtype
    autocast = prefill_dtype is not None and prefill_dtype != weights
    with torch.autocast(device.type, dtype=prefill_dtype or weights, enabled=autocast):
        out = lm_forward(lm, inputs_embeds, mask, positions, use_cache=True, last_logits_only=True)
    cache = output_cache(out)
    logits_out = out.logits
    lean = lean and lean_decode_supported(lm)
    finished = [False] * batch
    tokens: list[list[int]] = [[] for _ in range(batch)]
    # the tenths rule follows each answer through the grammar: the mask's own states when
    # constrained, else its own (None once a free answer leaves the grammar)
    digits = None
    if tenths == "mean":
        bound = integer_digits if constrained else 3  # free: what parse_coordinate accepts
        digits = constrained_vocabulary(tokenizer, delimiter_id, logits_out.shape[-1], bound)
    tracked: list[GrammarState | None] = states if constrained else [CoordinateGrammar.start] * batch  # type: ignore[assignment]

    def take(row: int, token: int) -> None:
        tokens[row].append(token)
        if vocab is not None:
            states[row] = vocab.next_state(states[row], token)
        if digits is not None and not constrained:
            tracked[row] = digits.track(tracked[row], token)
        finished[row] = token == delimiter_id or len(tokens[row]) >= max_new_tokens

    while True:
        logits = logits_out[:, -1, :].float()
        if constrained:
            if vocab is None:
                vocab = constrained_vocabulary(tokenizer, delimiter_id, logits.shape[-1], integer_digits)
            allowed = torch.zeros_like(logits, dtype=torch.bool)
            for row in range(batch):
                allowed[row, vocab.allowed(states[row]).to(device)] = True
            logits = logits.masked_fill(~allowed, float("-inf"))
        chosen = logits.argmax(dim=-1).tolist()
        if digits is not None:
            _mean_tenths(chosen, logits, digits, tracked, finished)
        new: list[list[int]] = [[] for _ in range(batch)]
        for row in range(batch):
            if finished[row]:
                continue
            take(row, int(chosen[row]))
            new[row].append(tokens[row][-1])
            while skip_forced and vocab is not None and not finished[row]:
                forced = vocab.forced(states[row])
                if forced is None:
                    break
                take(row, forced)
                new[row].append(forced)
        if all(finished):
            break
        # the next step's input: each unfinished row's new tokens, left-padded to the longest
        # (a finished row's last tokens never need a forward: they are masked pads here)
        width = max(len(new[row]) for row in range(batch) if not finished[row])
        ids = torch.full((batch, width), pad_id, dtype=torch.long)
        step_mask = torch.zeros((batch, width), dtype=mask.dtype)
        for row in range(batch):
            if not finished[row] and new[row]:
                ids[row, width - len(new[row]) :] = torch.tensor(new[row])
                step_mask[row, width - len(new[row]) :] = 1
        ids, step_mask = ids.to(device), step_mask.to(device)
        step_positions = next_position[:, None] + (step_mask.cumsum(-1) - 1).clamp(min=0)
        next_position = next_position + step_mask.sum(-1)
        mask = torch.cat([mask, step_mask], dim=1)
        if lean:
            logits_out = lean_decode_step(lm, embed(ids), mask, step_positions, cache)
        else:
            out = lm_forward(lm, embed(ids), mask, step_positions, cache=cache, use_cache=True, last_logits_only=True)
            cache, logits_out = output_cache(out), out.logits
    texts = []
    for ids_row in tokens:
        body = ids_row[: ids_row.index(delimiter_id)] if delimiter_id in ids_row else ids_row
        texts.append(tokenizer.decode(body, skip_special_tokens=False))
    return Generation(texts, tokens, [delimiter_id in ids_row for ids_row in tokens])


def _mean_tenths(
    chosen: list[int],
    logits: torch.Tensor,
    digits: ConstrainedVocabulary,
    tracked: list[GrammarState | None],
    finished: list[bool],
) -> None:
    """In place: each unfinished row about to write a tenths digit writes the one nearest the mean
    of its ten digits' softmax (a choice that is no digit, in free decoding, is left alone)."""
    ids = digits.digit_ids().to(logits.device)
    id_list = ids.tolist()
    for row, token in enumerate(chosen):
        if finished[row] or not digits.tenths_next(tracked[row]) or token not in id_list:
            continue
        p = torch.softmax(logits[row, ids].double(), dim=-1)
        mean = float((p * torch.arange(10, dtype=p.dtype, device=p.device)).sum())
        chosen[row] = id_list[min(int(mean + 0.5), 9)]


# ----------------------------------------------------------------------------- snapping


def _floor_distance(points: np.ndarray, agent_position: np.ndarray) -> np.ndarray:
    delta = np.asarray(points, dtype=np.float64).reshape(-1, 3) - np.asarray(agent_position, dtype=np.float64)
    return np.hypot(delta[:, 0], delta[:, 2])


def eligible_frontiers(
    frontiers: Sequence[Frontier], agent_position: np.ndarray, ratio: float, ratio_floor: float = 0.5
) -> np.ndarray:
    """Boolean mask of frontiers that pass the distance-ratio guardrail."""
    waypoints = np.stack([f.waypoint for f in frontiers]) if frontiers else np.zeros((0, 3))
    return eligible_waypoints(waypoints, agent_position, ratio, ratio_floor)


def frontier_guardrail(ratio: float, ratio_floor: float = 0.5) -> Callable[[AgentView], np.ndarray]:
    """SoftNav's guardrail as a mask of a view's frontiers: what an agent held to the frontiers
    SoftNav's answers may snap to can choose (the frontier baselines' and an SFT teacher's)."""

    def eligible(view: AgentView) -> np.ndarray:
        return eligible_frontiers(view.frontiers, view.position, ratio, ratio_floor)

    return eligible


def eligible_waypoints(
    waypoints: np.ndarray, agent_position: np.ndarray, ratio: float, ratio_floor: float = 0.5
) -> np.ndarray:
    """The guardrail on (N, 3) frontier waypoints: within `ratio` x the nearest one's floor distance
    (at least `ratio_floor`). Stored samples hold waypoints, not `Frontier`s."""
    if ratio < 1.0:
        raise ValueError(f"the guardrail ratio must be >= 1, got {ratio}")
    if not len(waypoints):
        return np.zeros(0, dtype=bool)
    dist = _floor_distance(waypoints, agent_position)
    reference = max(float(dist.min()), ratio_floor)
    return dist <= ratio * reference + 1e-9


def _object_target(obj: SceneObject, agent_position: np.ndarray) -> np.ndarray:
    center = np.asarray(obj.center, dtype=np.float64)
    return np.array([center[0], float(agent_position[1]), center[2]])


def snap_to_candidate(
    xy_episode: tuple[float, float] | np.ndarray,
    frontiers: Sequence[Frontier],
    objects: Sequence[SceneObject],
    agent_position: np.ndarray,
    frame: EpisodeFrame,
    ratio: float = 2.0,
    *,
    include_objects: bool = True,
    ratio_floor: float = 0.5,
    object_radius: float = 0.0,
    raw_output: str = "",
) -> Decision:
    """The nearest eligible candidate to an episode-frame answer (rule in the module docstring)."""
    xy = np.asarray(xy_episode, dtype=np.float64).reshape(-1)
    if xy.shape != (2,) or not np.all(np.isfinite(xy)):
        raise ValueError(f"xy_episode must be two finite numbers, got {xy_episode!r}")
    if object_radius < 0 or not np.isfinite(object_radius):
        raise ValueError(f"object_radius must be a finite number of metres >= 0 (0: no radius), got {object_radius}")
    agent = np.asarray(agent_position, dtype=np.float64).reshape(3)
    points: list[np.ndarray] = []
    meta: list[tuple[int, int, np.ndarray]] = []  # kind, entity id, world target
    ok = eligible_frontiers(frontiers, agent, ratio, ratio_floor)
    for frontier, eligible in zip(frontiers, ok, strict=True):
        if eligible:
            target = np.asarray(frontier.waypoint, dtype=np.float64)
            points.append(target)
            meta.append((FRONTIER, int(frontier.frontier_id), target))
    if include_objects:
        for obj in objects:
            target = _object_target(obj, agent)
            if object_radius and np.linalg.norm(frame.to_episode(target[None]).reshape(2) - xy) > object_radius:
                continue
            points.append(target)
            meta.append((OBJECT, int(obj.object_id), target))
    if not points:
        return rescue_decision(agent, raw_output)
    distance = np.linalg.norm(frame.to_episode(np.stack(points)).reshape(-1, 2) - xy, axis=1)
    kind, entity_id, target = meta[int(np.argmin(distance))]
    return Decision(
        target=target.copy(),
        kind=kind,
        entity_id=entity_id,
        stop_at_target=kind == OBJECT,
        raw_output=raw_output,
    )


def fallback_decision(frontiers: Sequence[Frontier], agent_position: np.ndarray, raw_output: str) -> Decision:
    """An unparseable answer: the frontier nearest the agent, else rescue; parse_ok=False either way."""
    agent = np.asarray(agent_position, dtype=np.float64).reshape(3)
    if not frontiers:
        return rescue_decision(agent, raw_output, parse_ok=False)
    nearest = frontiers[int(np.argmin(_floor_distance(np.stack([f.waypoint for f in frontiers]), agent)))]
    return Decision(
        target=np.asarray(nearest.waypoint, dtype=np.float64).copy(),
        kind=FRONTIER,
        entity_id=int(nearest.frontier_id),
        stop_at_target=False,
        raw_output=raw_output,
        parse_ok=False,
    )


def decide_from_text(
    text: str,
    frontiers: Sequence[Frontier],
    objects: Sequence[SceneObject],
    agent_position: np.ndarray,
    frame: EpisodeFrame,
    cfg: DecisionConfig,
) -> Decision:
    """Parse the LM's answer and snap it; the one entry point an agent needs after generation."""
    try:
        xy = parse_coordinate(text)
    except CoordinateParseError:
        return fallback_decision(frontiers, agent_position, text)
    return snap_to_candidate(
        xy,
        frontiers,
        objects,
        agent_position,
        frame,
        cfg.ratio,
        include_objects=cfg.snap_to_objects,
        ratio_floor=cfg.ratio_floor,
        object_radius=cfg.object_snap_radius,
        raw_output=text,
    )
