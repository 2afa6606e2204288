"""Agents driven by the frozen 3D scene encoder: MTU3D's 3d-policy and an encoder recogniser.

Both encode the agent's own view once per decision (never per frame) with the scene encoder's
stage-2 heads and never read privileged state:

* `ThreeDPolicyAgent` is MTU3D's rule: the decision head says "object" → go to the object with
  the highest grounding logit and stop there; otherwise the frontier with the highest
  frontier-choice logit, less `distance_weight` per metre away when that weight is set;
  nothing to choose → the protocol's rescue.
* `EncoderRecogniser` lets the frontier baselines recognise goals with the same encoder.

Both ask one `StopRule` whether the best-grounded object is the goal: the decision head says
"object", its grounding probability reaches a threshold, and (optionally) the open-vocabulary
head names it the instruction's category. When no frontier is left and the rule accepts no
object of the bank, the rule's `exhausted` setting says what follows: go to the object it scores
best and stop there (`best-object`, the default), or the protocol's rescue (`rescue`, MTU3D's
and the paper's), which in a home already explored stops in place (docs/deviations.md §17).
With `reserve_steps` set, the same best object is taken once the step budget runs that low,
frontiers left or not: an episode that would time out gets one try (off by default).

They use the encoder through the `ViewEncoder` seam (`policy.scene_encoding`); this project's
`SceneEncoder` is adapted there, any other encoder that implements the seam works as it is.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from softnav.checkpoint_parts import ENCODER_DIR
from softnav.encoders.image_goal import ImageGoalMap, image_goal_dir
from softnav.encoders.scene import CONFIG_NAME, NovelNameStop, SceneEncoder
from softnav.encoders.text import TextEncoder
from softnav.policy.baselines import frontier_decision, frontier_distances, object_decision
from softnav.policy.protocol import AgentView, rescue_decision
from softnav.policy.scene_encoding import HeadReadout, ViewEncoder, as_view_encoder, freeze, goal_name
from softnav.types import Decision, EpisodeSpec, Frame, SceneObject


def resolve_encoder_dir(checkpoint: str | Path, option: str = "--checkpoint") -> Path:
    """A scene-encoder checkpoint directory: `checkpoint` itself or its `encoder/` subdirectory;
    `option` is the command-line option the path came from, for the error."""
    path = Path(checkpoint)
    for candidate in (path, path / ENCODER_DIR):
        if (candidate / CONFIG_NAME).is_file():
            return candidate
    raise FileNotFoundError(
        f"{option} {path}: no scene encoder there (expected {CONFIG_NAME} in it or in {ENCODER_DIR}/;"
        " write one with `softnav train encoder --out DIR`)"
    )


def load_frozen_encoder(checkpoint: str | Path, text_encoder: TextEncoder | None = None) -> SceneEncoder:
    """Load a trained encoder for use downstream: eval mode, no gradients, ever. MiniLM is loaded
    now, with the encoder, rather than inside the first episode that reads it."""
    model = SceneEncoder.from_pretrained(resolve_encoder_dir(checkpoint), text_encoder)
    _ = model.text_encoder
    return freeze(model)


def load_image_goal_map(checkpoint: str | Path) -> ImageGoalMap:
    """The image-goal map fitted for an encoder checkpoint (`softnav train image-goals`), frozen."""
    directory = image_goal_dir(resolve_encoder_dir(checkpoint))
    if not directory.is_dir():
        raise FileNotFoundError(
            f"{checkpoint}: its encoder has no image-goal map ({directory} is missing); fit one with"
            f" `softnav train image-goals --encoder {checkpoint}`, or set eval.image_goals=category"
        )
    return ImageGoalMap.from_pretrained(directory)


def read_heads(encoder: ViewEncoder | SceneEncoder, view: AgentView, naming: bool = False) -> HeadReadout:
    """The encoder's heads on one view (one forward pass, no gradients); `naming` adds the
    open-vocabulary head's probability that each object is what the instruction names."""
    heads = as_view_encoder(encoder).encode_view(view, naming=naming).heads
    if heads is None:
        raise ValueError(f"{type(encoder).__name__} has no navigation heads; the 3d-policy needs them")
    return heads


def novel_goal_probs(grounding_probs: np.ndarray, naming_probs: np.ndarray | None, weight: float) -> np.ndarray:
    """A goal probability for a name outside training: sigmoid(grounding logit + `weight` x log naming
    probability). The naming probability (calibrated stacking against every training name) says the
    object is not better named by a name the encoder knows, which the grounding head cannot say."""
    if weight == 0:
        return np.asarray(grounding_probs, dtype=np.float64)
    if naming_probs is None:
        raise ValueError("a naming weight needs the open-vocabulary head's naming probabilities")
    eps = 1e-12
    g = np.clip(np.asarray(grounding_probs, dtype=np.float64), eps, 1 - eps)
    logit = np.log(g) - np.log1p(-g) + weight * np.log(np.clip(np.asarray(naming_probs, dtype=np.float64), eps, 1.0))
    return 1.0 / (1.0 + np.exp(-logit))


BEST_OBJECT = "best-object"
RESCUE = "rescue"
EXHAUSTED = (BEST_OBJECT, RESCUE)  # what `StopRule.exhausted` may say


@dataclass(frozen=True)
class StopRule:
    """When the encoder's verdict on a view is "the goal is this object" (shared by the 3d-policy and
    the encoder recogniser, so the two differ only in how they explore).

    The decision head must say "object" (logit above the encoder's calibrated threshold), the best
    grounded object must be grounded at least `min_grounding`, and, with `min_naming` > 0, the
    open-vocabulary head must name it the instruction's category with at least that probability
    against every training name: a second, independent head, trained on every object seen rather
    than on the few decisions with the goal in view, that vetoes most false stops but also many
    right ones (off by default: docs/deviations.md §5 says how that was chosen).

    For a goal name outside the encoder's training vocabulary, an encoder calibrated for such names
    (`ViewEncoder.novel_name_stop`) supplies the decision threshold and the least goal probability
    instead, and the goal probability also reads the naming head (`novel_rule`, `novel_goal_probs`).

    `exhausted` is what an agent does when no frontier is left and no object passes the rule:
    `best-object` goes to the object of highest goal probability (the rule's own ranking, without
    its thresholds) and stops there, since a lifelong agent's later sub-tasks start in a home it
    has already explored, where a rescue finds nothing new and stops in place; `rescue` is the
    protocol's rescue (`exhausted_index`).

    `reserve_steps` > 0: with that many steps or fewer left in the budget (`AgentView.steps_left`)
    and no object accepted, the `best-object` choice is taken although frontiers are left, since
    exploring on can only end in a timeout, which never succeeds; a view that does not know its
    budget (a robot's) never triggers it, nor does `rescue`.
    """

    min_grounding: float = 0.5
    min_naming: float = 0.0
    exhausted: str = BEST_OBJECT
    reserve_steps: int = 0

    def __post_init__(self) -> None:
        for name in ("min_grounding", "min_naming"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not 0.0 <= float(value) <= 1.0:
                raise ValueError(f"stop rule {name} {value!r}: expected a probability in [0, 1]")
        if self.exhausted not in EXHAUSTED:
            raise ValueError(f"stop rule exhausted {self.exhausted!r}: expected one of {', '.join(EXHAUSTED)}")
        if isinstance(self.reserve_steps, bool) or not isinstance(self.reserve_steps, int) or self.reserve_steps < 0:
            raise ValueError(f"stop rule reserve_steps {self.reserve_steps!r}: expected a whole number of steps >= 0")

    def out_of_budget(self, view: AgentView) -> bool:
        """Whether `view`'s budget is down to the reserve (never when the reserve is 0 or the budget
        is not known)."""
        return self.reserve_steps > 0 and view.steps_left is not None and view.steps_left <= self.reserve_steps

    def check(self, encoder: ViewEncoder) -> None:
        if self.min_naming > 0 and not encoder.vocabulary:
            raise ValueError(
                "the naming gate (eval.naming_threshold > 0) needs the encoder's training vocabulary"
                " (vocabulary.json, written by `softnav train encoder`; scripts/calibrate_encoder.py adds it to"
                " an older checkpoint); or set eval.naming_threshold=0"
            )

    def novel_rule(self, encoder: ViewEncoder, instruction: str | None) -> NovelNameStop | None:
        """The encoder's rule for a goal name outside its training vocabulary, when it has one and
        `instruction` is such a name (`train.stop_calibration`: a name it never saw is grounded
        less confidently and less accurately); None: the trained names' rule, which a goal without
        a name (None: an image goal read from its image, `goal_name`) gets too."""
        novel = encoder.novel_name_stop
        if instruction is None:
            return None
        if novel is not None and encoder.vocabulary and instruction not in encoder.vocabulary:
            return novel
        return None

    def needs_naming(self, encoder: ViewEncoder, instruction: str | None) -> bool:
        """Whether the rule reads the open-vocabulary head for this instruction."""
        novel = self.novel_rule(encoder, instruction)
        return self.min_naming > 0 or (novel is not None and novel.naming_weight > 0)

    def read(self, encoder: ViewEncoder, view: AgentView) -> HeadReadout:
        return read_heads(encoder, view, naming=self.needs_naming(encoder, goal_name(encoder, view)))

    def goal_probs(self, encoder: ViewEncoder, heads: HeadReadout, instruction: str | None) -> np.ndarray:
        """Each object's probability of being the goal: what the rule ranks objects by."""
        novel = self.novel_rule(encoder, instruction)
        if novel is None:
            return np.asarray(heads.grounding_probs, dtype=np.float64)
        return novel_goal_probs(heads.grounding_probs, heads.naming_probs, novel.naming_weight)

    def goal_index(self, encoder: ViewEncoder, heads: HeadReadout, instruction: str | None) -> int | None:
        """The index of the object that is the goal, or None."""
        novel = self.novel_rule(encoder, instruction)
        decision_threshold = encoder.decision_threshold if novel is None else novel.decision_threshold
        if not len(heads.grounding_probs) or heads.decision_logit <= decision_threshold:
            return None
        probs = self.goal_probs(encoder, heads, instruction)
        least = self.min_grounding if novel is None else novel.min_grounding
        best = int(np.argmax(probs))
        if probs[best] < least:
            return None
        if heads.naming_probs is not None and heads.naming_probs[best] < self.min_naming:
            return None
        return best

    def exhausted_index(self, encoder: ViewEncoder, heads: HeadReadout, instruction: str | None) -> int | None:
        """With no frontier left and no object accepted: the object to go to and stop at (the best
        goal probability, no threshold and no decision head), or None for the rescue."""
        if self.exhausted == RESCUE or not len(heads.grounding_probs):
            return None
        return int(np.argmax(self.goal_probs(encoder, heads, instruction)))

    def decide(self, encoder: ViewEncoder, heads: HeadReadout, view: AgentView) -> Decision | None:
        """The rule's part of a decision: the accepted goal object (drive there and stop); with no
        frontier left, what `exhausted` says (an object, or the rescue), and with the budget down to
        the reserve its object; None: explore a frontier."""
        goal = self.fallback_goal(encoder, heads, view)
        if goal is not None:
            return object_decision(view.objects[goal], float(view.position[1]))
        if view.frontiers:
            return None
        return rescue_decision(view.position)

    def fallback_goal(self, encoder: ViewEncoder, heads: HeadReadout, view: AgentView) -> int | None:
        """The object to go to and stop at: the accepted goal, else, with no frontier left or the
        budget down to the reserve, the `exhausted` choice; None: explore on (or rescue)."""
        if not view.objects:
            return None
        instruction = goal_name(encoder, view)
        goal = self.goal_index(encoder, heads, instruction)
        if goal is None and (not view.frontiers or self.out_of_budget(view)):
            goal = self.exhausted_index(encoder, heads, instruction)
        return goal


class ThreeDPolicyAgent:
    """MTU3D's navigation rule on the frozen encoder's decision, grounding and frontier heads.

    MTU3D goes to the best-grounded object whenever the decision head says "object". Here the
    `StopRule` decides whether that object is the goal (by default: also grounded at least 0.5,
    the encoder recogniser's rule), so that a confident "object" decision about an object that is
    not the goal explores on instead of stopping there; `StopRule(0, 0, "rescue")` is MTU3D's rule.
    With nothing left to explore and no object accepted, the rule's `exhausted` setting decides.

    `distance_weight` (logit per metre, Euclidean as for nearest-frontier) trades the frontier
    head's preference against the walk to it: 0 is MTU3D's argmax, a large weight is
    nearest-frontier. The frontier head is trained on one decision at a time and knows nothing
    of the cost of crossing the home back and forth between decisions (docs/deviations.md §5).
    """

    name = "3d-policy"

    def __init__(
        self, encoder: ViewEncoder | SceneEncoder, stop_rule: StopRule | None = None, distance_weight: float = 0.0
    ) -> None:
        if not isinstance(distance_weight, (int, float)) or not np.isfinite(distance_weight) or distance_weight < 0:
            raise ValueError(f"frontier distance weight {distance_weight!r}: expected a number >= 0 (logit per metre)")
        self.encoder = as_view_encoder(encoder)
        self.stop_rule = stop_rule or StopRule()
        self.stop_rule.check(self.encoder)
        self.distance_weight = float(distance_weight)
        self.last_readout: HeadReadout | None = None

    def reset(self, episode: EpisodeSpec) -> None:
        self.last_readout = None

    def observe(self, frame: Frame) -> None:
        return None

    def decide(self, view: AgentView) -> Decision:
        if not view.frontiers and not view.objects:
            self.last_readout = None
            return rescue_decision(view.position)
        heads = self.stop_rule.read(self.encoder, view)
        self.last_readout = heads
        decision = self.stop_rule.decide(self.encoder, heads, view)
        if decision is not None:
            return decision
        return frontier_decision(self.choose_frontier(heads, view), view)

    def choose_frontier(self, heads: HeadReadout, view: AgentView) -> int:
        scores = heads.frontier_logits
        if self.distance_weight:
            scores = scores - self.distance_weight * frontier_distances(view)
        return int(np.argmax(scores))


class ThreeDPolicySettings(Protocol):
    """The `eval.*` settings of the 3d-policy (`evaluate.config.EvalConfig` has them)."""

    recogniser_threshold: float
    naming_threshold: float
    exhausted: str
    reserve_steps: int
    frontier_distance_weight: float


def stop_rule(settings: ThreeDPolicySettings) -> StopRule:
    """The encoder agents' shared stop rule from the `eval.*` settings."""
    return StopRule(
        min_grounding=settings.recogniser_threshold, min_naming=settings.naming_threshold,
        exhausted=settings.exhausted, reserve_steps=settings.reserve_steps,
    )  # fmt: skip


def three_d_policy(encoder: ViewEncoder | SceneEncoder, settings: ThreeDPolicySettings) -> ThreeDPolicyAgent:
    """The 3d-policy as configured: the agent evaluated and the SFT teacher are built here alike."""
    rule = stop_rule(settings)
    return ThreeDPolicyAgent(encoder, rule, settings.frontier_distance_weight)


class EncoderRecogniser:
    """The goal is the object the `StopRule` accepts (frontier baselines with learned recognition);
    with no frontier left in the view, or the budget down to the rule's reserve, the object the
    rule's `exhausted` setting names, if any (the frontier agent would otherwise rescue, as the
    3d-policy would)."""

    def __init__(self, encoder: ViewEncoder | SceneEncoder, stop_rule: StopRule | None = None) -> None:
        self.encoder = as_view_encoder(encoder)
        self.stop_rule = stop_rule or StopRule()
        self.stop_rule.check(self.encoder)
        self.last_readout: HeadReadout | None = None

    def reset(self, episode: EpisodeSpec) -> None:
        self.last_readout = None

    def find_goal(self, view: AgentView) -> SceneObject | None:
        if not view.objects:
            self.last_readout = None
            return None
        heads = self.stop_rule.read(self.encoder, view)
        self.last_readout = heads
        goal = self.stop_rule.fallback_goal(self.encoder, heads, view)
        return None if goal is None else view.objects[goal]
