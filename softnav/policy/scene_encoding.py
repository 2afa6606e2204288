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
from softnav.encoders.image_goal import ImageGoalMap
from softnav.encoders.scene import NovelNameStop, SceneEncoder, SceneOutput
from softnav.encoders.text import TextEncoder, TextFeatures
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
        return EncodedView(tokens, _readout(out, nf, no, names))


def _readout(out: SceneOutput, nf: int, no: int, naming_probs: np.ndarray | None) -> HeadReadout:
    """The heads of one encoded decision, trimmed to its `nf` frontiers and `no` objects."""
    return HeadReadout(
        decision_logit=float(out.decision_logits[0]),
        frontier_logits=out.frontier_logits[0, :nf].cpu().numpy().astype(np.float64),
        grounding_probs=torch.sigmoid(out.grounding_logits[0, :no]).cpu().numpy().astype(np.float64),
        naming_probs=naming_probs,
    )


class ImageGoalSceneEncoder(FrozenSceneEncoder):
    """Our encoder conditioned on an image goal's view, where the view has one, through an
    `ImageGoalMap` (`encoders/image_goal.py`); on every other goal it is `FrozenSceneEncoder`.

    The image stands in for the goal's name everywhere the encoder reads it: the goal-conditioning
    features, and the open-vocabulary naming, where it is an entry that is never a training name.
    Its goal has no name (`goal_name`), so stop rules apply the trained names' rule to it.
    """

    reads_goal_images = True

    def __init__(self, encoder: SceneEncoder, image_goals: ImageGoalMap) -> None:
        super().__init__(encoder)
        if image_goals.text_dim != encoder.text_encoder.dim:
            raise ValueError(
                f"the image-goal map predicts {image_goals.text_dim}-d text states, the encoder reads"
                f" {encoder.text_encoder.dim}-d ones: fit the map for this encoder"
            )
        self.image_goals = image_goals.eval()
        self._last: tuple[np.ndarray, TextFeatures] | None = None  # a sub-task's image is one array

    def goal_features(self, image: np.ndarray) -> TextFeatures:
        if self._last is None or (self._last[0] is not image and not np.array_equal(self._last[0], image)):
            with torch.no_grad():
                self._last = (image, self.image_goals.text_features(image))
        return self._last[1]

    def encode_view(self, view: AgentView, naming: bool = False) -> EncodedView:
        if view.goal_image is None:
            return super().encode_view(view, naming)
        goal = self.goal_features(view.goal_image)
        feats = view_features(view, self.encoder.cfg.features)
        with torch.no_grad():
            tokens, out = self.encoder.encode_features(feats, view.instruction, text=goal)
        names = None
        if naming:
            probs = self.encoder.naming_probs(out, view.instruction, embedding=goal.pooled[0])
            names = probs[0, : feats.n_objects].cpu().numpy().astype(np.float64)
        return EncodedView(tokens, _readout(out, feats.n_frontiers, feats.n_objects, names))


def goal_name(encoder: ViewEncoder, view: AgentView) -> str | None:
    """The name of the view's goal as `encoder` reads it: its instruction, or None for an image goal
    read from its image (`ImageGoalSceneEncoder`), which names nothing."""
    if view.goal_image is not None and getattr(encoder, "reads_goal_images", False):
        return None
    return view.instruction


def as_view_encoder(encoder: ViewEncoder | SceneEncoder) -> ViewEncoder:
    """`encoder` behind the seam: this project's `SceneEncoder` is adapted, anything else that
    implements `ViewEncoder` is used as it is."""
    if isinstance(encoder, SceneEncoder):
        return FrozenSceneEncoder(encoder)
    if not isinstance(encoder, ViewEncoder):
        raise TypeError(f"{type(encoder).__name__} is not a scene encoder: expected a ViewEncoder or SceneEncoder")
    return encoder
