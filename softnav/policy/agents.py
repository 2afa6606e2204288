"""Agents driven by the frozen 3D scene encoder: MTU3D's 3d-policy and an encoder recogniser.

Both encode the agent's own view once per decision (never per frame) with the scene encoder's
stage-2 heads and never read privileged state:

* `ThreeDPolicyAgent` is MTU3D's rule: the decision head says "object" → go to the object with
  the highest grounding logit and stop there; otherwise the frontier with the highest
  frontier-choice logit; nothing to choose → the protocol's rescue.
* `EncoderRecogniser` lets the frontier baselines recognise goals with the same encoder: the
  decision head says "object" and the best grounding probability reaches a threshold.

`view_features` is the one place a view becomes encoder features, so the decision lists the
teacher writes and what these agents see at test time are the same arrays.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from softnav.encoders.config import FeatureConfig
from softnav.encoders.features import SceneFeatures, scene_features
from softnav.encoders.scene import CONFIG_NAME, SceneEncoder
from softnav.encoders.text import TextEncoder
from softnav.policy.baselines import frontier_decision, object_decision, rescue_decision
from softnav.policy.protocol import AgentView
from softnav.types import Decision, EpisodeSpec, Frame, Pose, SceneObject

ENCODER_SUBDIR = "encoder"  # where `softnav train encoder --out DIR` puts the checkpoint


def view_features(view: AgentView, cfg: FeatureConfig) -> SceneFeatures:
    """The agent's frontiers and object bank at a decision, as the scene encoder reads them."""
    maps = np.stack([view.occupancy.obstacle, view.occupancy.explored])
    pose = Pose(tuple(float(v) for v in view.position), float(view.yaw))  # type: ignore[arg-type]
    return scene_features(view.frontiers, view.objects, maps, view.occupancy.grid, pose, cfg)


def resolve_encoder_dir(checkpoint: str | Path) -> Path:
    """A scene-encoder checkpoint directory: `checkpoint` itself or its `encoder/` subdirectory."""
    path = Path(checkpoint)
    for candidate in (path, path / ENCODER_SUBDIR):
        if (candidate / CONFIG_NAME).is_file():
            return candidate
    raise FileNotFoundError(
        f"--checkpoint {path}: no scene encoder there (expected {CONFIG_NAME} in it or in {ENCODER_SUBDIR}/;"
        " write one with `softnav train encoder --out DIR`)"
    )


def load_frozen_encoder(checkpoint: str | Path, text_encoder: TextEncoder | None = None) -> SceneEncoder:
    """Load a trained encoder for use downstream: eval mode, no gradients, ever."""
    model = SceneEncoder.from_pretrained(resolve_encoder_dir(checkpoint), text_encoder)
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


def read_heads(encoder: SceneEncoder, view: AgentView) -> HeadReadout:
    """One forward pass of the frozen encoder over the view (no gradients)."""
    feats = view_features(view, encoder.cfg.features)
    with torch.no_grad():
        _, out = encoder.encode_features(feats, view.instruction)
    nf, no = feats.n_frontiers, feats.n_objects
    return HeadReadout(
        decision_logit=float(out.decision_logits[0]),
        frontier_logits=out.frontier_logits[0, :nf].cpu().numpy().astype(np.float64),
        grounding_probs=torch.sigmoid(out.grounding_logits[0, :no]).cpu().numpy().astype(np.float64),
    )


class ThreeDPolicyAgent:
    """MTU3D's navigation rule on the frozen encoder's decision, grounding and frontier heads.

    MTU3D goes to the best-grounded object whenever the decision head says "object". Here that
    object must also be grounded with probability at least `min_grounding` (the encoder
    recogniser's threshold), so that a confident "object" decision about an object that is not
    the goal explores on instead of stopping there; `min_grounding = 0` is MTU3D's rule.
    """

    name = "3d-policy"

    def __init__(self, encoder: SceneEncoder, min_grounding: float = 0.5) -> None:
        if not isinstance(min_grounding, (int, float)) or not 0.0 <= float(min_grounding) <= 1.0:
            raise ValueError(f"3d-policy min_grounding {min_grounding!r}: expected a probability in [0, 1]")
        self.encoder = freeze(encoder)
        self.min_grounding = float(min_grounding)
        self.last_readout: HeadReadout | None = None

    def reset(self, episode: EpisodeSpec) -> None:
        self.last_readout = None

    def observe(self, frame: Frame) -> None:
        return None

    def decide(self, view: AgentView) -> Decision:
        if not view.frontiers and not view.objects:
            self.last_readout = None
            return rescue_decision(view)
        heads = read_heads(self.encoder, view)
        self.last_readout = heads
        if view.objects and heads.decision_logit > self.encoder.decision_threshold:
            best = int(np.argmax(heads.grounding_probs))
            if heads.grounding_probs[best] >= self.min_grounding:
                return object_decision(view.objects[best], float(view.position[1]))
        if view.frontiers:
            return frontier_decision(int(np.argmax(heads.frontier_logits)), view)
        return rescue_decision(view)  # objects but none is the goal, and nothing left to explore


class EncoderRecogniser:
    """The goal is the best-grounded object when the decision head says "object" and its
    grounding probability is at least `threshold`."""

    def __init__(self, encoder: SceneEncoder, threshold: float = 0.5) -> None:
        if not isinstance(threshold, (int, float)) or not 0.0 <= float(threshold) <= 1.0:
            raise ValueError(f"recogniser threshold {threshold!r}: expected a probability in [0, 1]")
        self.encoder = freeze(encoder)
        self.threshold = float(threshold)
        self.last_readout: HeadReadout | None = None

    def reset(self, episode: EpisodeSpec) -> None:
        self.last_readout = None

    def find_goal(self, view: AgentView) -> SceneObject | None:
        if not view.objects:
            self.last_readout = None
            return None
        heads = read_heads(self.encoder, view)
        self.last_readout = heads
        best = int(np.argmax(heads.grounding_probs))
        if heads.decision_logit > self.encoder.decision_threshold and heads.grounding_probs[best] >= self.threshold:
            return view.objects[best]
        return None
