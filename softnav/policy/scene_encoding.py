"""The scene-encoder seam: what an agent asks of a 3D scene encoder, and the one adapter for ours.

An agent hands a `ViewEncoder` its own view of a decision (`AgentView`: frontiers, object bank,
maps, pose, instruction) and gets back an `EncodedView`: one `SceneTokens` embedding per
frontier and per object (frontiers first), and, from an encoder that has navigation heads, their
verdict (`HeadReadout`). The SoftNav agent reads the tokens; the 3d-policy and the encoder
recogniser read the heads. Another encoder (features exported from MTU3D's PQ3D, say) plugs in
by implementing `ViewEncoder`; nothing in the agents changes (`docs/architecture.md` §7).

`FrozenSceneEncoder` adapts this project's `SceneEncoder`: `view_features` is the one place a view
becomes its input features, so the decision lists the teacher writes and what the agents see at
test time are the same arrays.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from softnav.encoders.config import FeatureConfig
from softnav.encoders.features import SceneFeatures, scene_features
from softnav.encoders.scene import NovelNameStop, SceneEncoder
from softnav.encoders.text import TextEncoder
from softnav.policy.protocol import AgentView
from softnav.types import Pose, SceneTokens


@dataclass
class HeadReadout:
    """The heads' verdict on one decision, trimmed to the real entities."""

    decision_logit: float  # > encoder.decision_threshold: "go to an object"
    frontier_logits: np.ndarray  # (Nf,)
    grounding_probs: np.ndarray  # (No,) sigmoid of the grounding logits
    naming_probs: np.ndarray | None = None  # (No,) P(object is the instruction's name), open-vocabulary head


@dataclass
class EncodedView:
    """One decision's view, encoded: the tokens and (when the encoder has them) its heads' verdict."""

    tokens: SceneTokens
    heads: HeadReadout | None = None


@runtime_checkable
class ViewEncoder(Protocol):
    """A frozen 3D scene encoder as the agents use it."""

    decision_threshold: float  # a "go to an object" decision logit must exceed this
    vocabulary: list[str]  # the names its open-vocabulary head was trained on ([] when none)
    novel_name_stop: NovelNameStop | None  # the stop rule for a goal name outside `vocabulary` (None: the same)

    @property
    def text_encoder(self) -> TextEncoder: ...  # the sentence encoder the token selector conditions on
    def encode_view(self, view: AgentView, naming: bool = False) -> EncodedView: ...


def view_features(view: AgentView, cfg: FeatureConfig) -> SceneFeatures:
    """The agent's frontiers and object bank at a decision, as the scene encoder reads them."""
    maps = np.stack([view.occupancy.obstacle, view.occupancy.explored])
    pose = Pose(tuple(float(v) for v in view.position), float(view.yaw))  # type: ignore[arg-type]
    return scene_features(view.frontiers, view.objects, maps, view.occupancy.grid, pose, cfg, view.frame)


def freeze(model: SceneEncoder) -> SceneEncoder:
    model.requires_grad_(False)
    return model.eval()


class FrozenSceneEncoder(nn.Module):
    """This project's `SceneEncoder` behind the `ViewEncoder` seam: eval mode, no gradients, ever."""

    def __init__(self, encoder: SceneEncoder) -> None:
        super().__init__()
        self.encoder = freeze(encoder)
        self.eval()

    @property
    def decision_threshold(self) -> float:
        return self.encoder.decision_threshold

    @property
    def vocabulary(self) -> list[str]:
        return self.encoder.vocabulary

    @property
    def novel_name_stop(self) -> NovelNameStop | None:
        return self.encoder.novel_name_stop

    @property
    def text_encoder(self) -> TextEncoder:
        return self.encoder.text_encoder

    def encode_view(self, view: AgentView, naming: bool = False) -> EncodedView:
        """One forward pass over the view; `naming` adds the open-vocabulary head's probability
        that each object is what the instruction names."""
        feats = view_features(view, self.encoder.cfg.features)
        with torch.no_grad():
            tokens, out = self.encoder.encode_features(feats, view.instruction)
        nf, no = feats.n_frontiers, feats.n_objects
        names = None
        if naming:
            names = self.encoder.naming_probs(out, view.instruction)[0, :no].cpu().numpy().astype(np.float64)
        heads = HeadReadout(
            decision_logit=float(out.decision_logits[0]),
            frontier_logits=out.frontier_logits[0, :nf].cpu().numpy().astype(np.float64),
            grounding_probs=torch.sigmoid(out.grounding_logits[0, :no]).cpu().numpy().astype(np.float64),
            naming_probs=names,
        )
        return EncodedView(tokens, heads)


def as_view_encoder(encoder: ViewEncoder | SceneEncoder) -> ViewEncoder:
    """`encoder` behind the seam: this project's `SceneEncoder` is adapted, anything else that
    implements `ViewEncoder` is used as it is."""
    if isinstance(encoder, SceneEncoder):
        return FrozenSceneEncoder(encoder)
    if not isinstance(encoder, ViewEncoder):
        raise TypeError(f"{type(encoder).__name__} is not a scene encoder: expected a ViewEncoder or SceneEncoder")
    return encoder
