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
head names it the instruction's category.

`view_features` is the one place a view becomes encoder features, so the decision lists the
teacher writes and what these agents see at test time are the same arrays.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from softnav.encoders.config import FeatureConfig
from softnav.encoders.features import SceneFeatures, scene_features
from softnav.encoders.scene import CONFIG_NAME, SceneEncoder
from softnav.encoders.text import TextEncoder
from softnav.policy.baselines import frontier_decision, frontier_distances, object_decision, rescue_decision
from softnav.policy.protocol import AgentView
from softnav.types import Decision, EpisodeSpec, Frame, Pose, SceneObject

ENCODER_SUBDIR = "encoder"  # where `softnav train encoder --out DIR` puts the checkpoint


def view_features(view: AgentView, cfg: FeatureConfig) -> SceneFeatures:
    """The agent's frontiers and object bank at a decision, as the scene encoder reads them."""
    maps = np.stack([view.occupancy.obstacle, view.occupancy.explored])
    pose = Pose(tuple(float(v) for v in view.position), float(view.yaw))  # type: ignore[arg-type]
    return scene_features(view.frontiers, view.objects, maps, view.occupancy.grid, pose, cfg, view.frame)


def resolve_encoder_dir(checkpoint: str | Path, option: str = "--checkpoint") -> Path:
    """A scene-encoder checkpoint directory: `checkpoint` itself or its `encoder/` subdirectory;
    `option` is the command-line option the path came from, for the error."""
    path = Path(checkpoint)
    for candidate in (path, path / ENCODER_SUBDIR):
        if (candidate / CONFIG_NAME).is_file():
            return candidate
    raise FileNotFoundError(
        f"{option} {path}: no scene encoder there (expected {CONFIG_NAME} in it or in {ENCODER_SUBDIR}/;"
        " write one with `softnav train encoder --out DIR`)"
    )


def load_frozen_encoder(checkpoint: str | Path, text_encoder: TextEncoder | None = None) -> SceneEncoder:
    """Load a trained encoder for use downstream: eval mode, no gradients, ever. MiniLM is loaded
    now, with the encoder, rather than inside the first episode that reads it."""
    model = SceneEncoder.from_pretrained(resolve_encoder_dir(checkpoint), text_encoder)
    _ = model.text_encoder
    return freeze(model)


def freeze(model: SceneEncoder) -> SceneEncoder:
    model.requires_grad_(False)
    return model.eval()


@dataclass
class HeadReadout:
    """The heads' verdict on one decision, trimmed to the real entities."""

    decision_logit: float  # > encoder.decision_threshold: "go to an object"
    frontier_logits: np.ndarray  # (Nf,)
    grounding_probs: np.ndarray  # (No,) sigmoid of the grounding logits
    naming_probs: np.ndarray | None = None  # (No,) P(object is the instruction's name), open-vocabulary head


def read_heads(encoder: SceneEncoder, view: AgentView, naming: bool = False) -> HeadReadout:
    """One forward pass of the frozen encoder over the view (no gradients); `naming` adds the
    open-vocabulary head's probability that each object is what the instruction names."""
    feats = view_features(view, encoder.cfg.features)
    with torch.no_grad():
        _, out = encoder.encode_features(feats, view.instruction)
    nf, no = feats.n_frontiers, feats.n_objects
    names = encoder.naming_probs(out, view.instruction)[0, :no].cpu().numpy().astype(np.float64) if naming else None
    return HeadReadout(
        decision_logit=float(out.decision_logits[0]),
        frontier_logits=out.frontier_logits[0, :nf].cpu().numpy().astype(np.float64),
        grounding_probs=torch.sigmoid(out.grounding_logits[0, :no]).cpu().numpy().astype(np.float64),
        naming_probs=names,
    )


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
    """

    min_grounding: float = 0.5
    min_naming: float = 0.0

    def __post_init__(self) -> None:
        for name in ("min_grounding", "min_naming"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not 0.0 <= float(value) <= 1.0:
                raise ValueError(f"stop rule {name} {value!r}: expected a probability in [0, 1]")

    def check(self, encoder: SceneEncoder) -> None:
        if self.min_naming > 0 and not encoder.vocabulary:
            raise ValueError(
                "the naming gate (eval.naming_threshold > 0) needs the encoder's training vocabulary"
                " (vocabulary.json, written by `softnav train encoder`; scripts/calibrate_encoder.py adds it to"
                " an older checkpoint); or set eval.naming_threshold=0"
            )

    def read(self, encoder: SceneEncoder, view: AgentView) -> HeadReadout:
        return read_heads(encoder, view, naming=self.min_naming > 0)

    def goal_index(self, encoder: SceneEncoder, heads: HeadReadout) -> int | None:
        """The index of the object that is the goal, or None."""
        if not len(heads.grounding_probs) or heads.decision_logit <= encoder.decision_threshold:
            return None
        best = int(np.argmax(heads.grounding_probs))
        if heads.grounding_probs[best] < self.min_grounding:
            return None
        if heads.naming_probs is not None and heads.naming_probs[best] < self.min_naming:
            return None
        return best


class ThreeDPolicyAgent:
    """MTU3D's navigation rule on the frozen encoder's decision, grounding and frontier heads.

    MTU3D goes to the best-grounded object whenever the decision head says "object". Here the
    `StopRule` decides whether that object is the goal (by default: also grounded at least 0.5,
    the encoder recogniser's rule), so that a confident "object" decision about an object that is
    not the goal explores on instead of stopping there; `StopRule(0, 0)` is MTU3D's rule.

    `distance_weight` (logit per metre, Euclidean as for nearest-frontier) trades the frontier
    head's preference against the walk to it: 0 is MTU3D's argmax, a large weight is
    nearest-frontier. The frontier head is trained on one decision at a time and knows nothing
    of the cost of crossing the home back and forth between decisions (docs/deviations.md §5).
    """

    name = "3d-policy"

    def __init__(self, encoder: SceneEncoder, stop_rule: StopRule | None = None, distance_weight: float = 0.0) -> None:
        if not isinstance(distance_weight, (int, float)) or not np.isfinite(distance_weight) or distance_weight < 0:
            raise ValueError(f"frontier distance weight {distance_weight!r}: expected a number >= 0 (logit per metre)")
        self.stop_rule = stop_rule or StopRule()
        self.stop_rule.check(encoder)
        self.encoder = freeze(encoder)
        self.distance_weight = float(distance_weight)
        self.last_readout: HeadReadout | None = None

    def reset(self, episode: EpisodeSpec) -> None:
        self.last_readout = None

    def observe(self, frame: Frame) -> None:
        return None

    def decide(self, view: AgentView) -> Decision:
        if not view.frontiers and not view.objects:
            self.last_readout = None
            return rescue_decision(view)
        heads = self.stop_rule.read(self.encoder, view)
        self.last_readout = heads
        goal = self.stop_rule.goal_index(self.encoder, heads) if view.objects else None
        if goal is not None:
            return object_decision(view.objects[goal], float(view.position[1]))
        if view.frontiers:
            return frontier_decision(self.choose_frontier(heads, view), view)
        return rescue_decision(view)  # objects but none is the goal, and nothing left to explore

    def choose_frontier(self, heads: HeadReadout, view: AgentView) -> int:
        scores = heads.frontier_logits
        if self.distance_weight:
            scores = scores - self.distance_weight * frontier_distances(view)
        return int(np.argmax(scores))


class ThreeDPolicySettings(Protocol):
    """The `eval.*` settings of the 3d-policy (`evaluate.config.EvalConfig` has them)."""

    recogniser_threshold: float
    naming_threshold: float
    frontier_distance_weight: float


def three_d_policy(encoder: SceneEncoder, settings: ThreeDPolicySettings) -> ThreeDPolicyAgent:
    """The 3d-policy as configured: the agent evaluated and the SFT teacher are built here alike."""
    rule = StopRule(min_grounding=settings.recogniser_threshold, min_naming=settings.naming_threshold)
    return ThreeDPolicyAgent(encoder, rule, settings.frontier_distance_weight)


class EncoderRecogniser:
    """The goal is the object the `StopRule` accepts (frontier baselines with learned recognition)."""

    def __init__(self, encoder: SceneEncoder, stop_rule: StopRule | None = None) -> None:
        self.stop_rule = stop_rule or StopRule()
        self.stop_rule.check(encoder)
        self.encoder = freeze(encoder)
        self.last_readout: HeadReadout | None = None

    def reset(self, episode: EpisodeSpec) -> None:
        self.last_readout = None

    def find_goal(self, view: AgentView) -> SceneObject | None:
        if not view.objects:
            self.last_readout = None
            return None
        heads = self.stop_rule.read(self.encoder, view)
        self.last_readout = heads
        goal = self.stop_rule.goal_index(self.encoder, heads)
        return None if goal is None else view.objects[goal]
