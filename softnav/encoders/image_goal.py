"""Image goals through the visual backbone into the scene encoder's goal conditioning.

The scene encoder is conditioned on its goal as MiniLM reads it (`TextFeatures`): token states the
entities cross-attend to, and a pooled embedding that the open-vocabulary grounding compares every
object with. A GOAT image goal is a view of one instance and names nothing, so `ImageGoalMap`
gives an image that same form:

1. the frozen visual backbone (the visual stream's DINOv3, `VisualStream.backbone`) reads the
   image; its patch grid is pooled over the whole frame and over the central window (the goal
   camera faces its instance), mean and spread of each channel;
2. a ridge map, fitted on the task's train split (`train/image_goals.py`), sends the pooled
   features to the mean MiniLM token state of the goal's category name, the instruction a
   category goal gives;
3. the prediction conditions the encoder as a one-token instruction: its only token state is the
   predicted mean state, and its pooled embedding that state normalised, as MiniLM pools.

The map is stored in an encoder directory's ``image_goal/`` (with the backbone it was fitted on),
so the checkpoint digest of a run covers it. An agent given ``eval.image_goals=visual`` reads the
image alone; with ``category`` (the default, as MTU3D runs GOAT) it reads the goal's name.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn
from torch.nn import functional as F

from softnav._configbase import from_dict, to_dict
from softnav.encoders.config import ImageGoalConfig
from softnav.encoders.text import TextFeatures
from softnav.encoders.visual import VisualStream

SUBDIR = "image_goal"
CONFIG_NAME = "image_goal_config.json"
WEIGHTS_NAME = "image_goal.safetensors"
VISUAL_SUBDIR = "visual"


def pool_grid(grid: torch.Tensor, centre_fraction: float) -> torch.Tensor:
    """(B, C, h, w) patch features -> (B, 4C): mean and standard deviation of each channel over the
    whole grid and over its central window (`centre_fraction` of each side, at least one patch)."""
    if grid.ndim != 4:
        raise ValueError(f"patch grid must be (B, C, h, w), got shape {tuple(grid.shape)}")
    h, w = grid.shape[-2:]
    ch, cw = max(1, round(h * centre_fraction)), max(1, round(w * centre_fraction))
    top, left = (h - ch) // 2, (w - cw) // 2
    centre = grid[..., top : top + ch, left : left + cw]
    parts = []
    for region in (grid, centre):
        flat = region.flatten(2)
        parts += [flat.mean(-1), flat.std(-1, unbiased=False)]
    return torch.cat(parts, dim=-1)


def one_token_instructions(states: torch.Tensor) -> TextFeatures:
    """(B, D) mean token states as B one-token instructions: each its state as the only token, and
    that state normalised as the pooled embedding (as MiniLM pools)."""
    return TextFeatures(states[:, None, :], torch.ones(len(states), 1, dtype=torch.bool), F.normalize(states, dim=-1))


class ImageGoalMap(nn.Module):
    """Goal image -> the goal-conditioning features a category name would give the scene encoder."""

    def __init__(self, visual: VisualStream, cfg: ImageGoalConfig, text_dim: int) -> None:
        super().__init__()
        cfg.check()
        self.cfg = cfg
        self.visual = visual
        width = int(visual.backbone.config.hidden_size)
        self.feature_dim = 4 * width
        self.text_dim = text_dim
        # features are standardised with the fit's statistics, then mapped linearly
        self.register_buffer("feature_mean", torch.zeros(self.feature_dim))
        self.register_buffer("feature_scale", torch.ones(self.feature_dim))
        self.register_buffer("weight", torch.zeros(self.feature_dim, text_dim))
        self.register_buffer("bias", torch.zeros(text_dim))
        self.requires_grad_(False)
        self.eval()

    @torch.no_grad()
    def features(self, images: np.ndarray | torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) or (H, W, 3) uint8 goal images -> (B, feature_dim) pooled backbone features, fp32."""
        stream = self.visual
        first = next(stream.parameters())
        pixels = stream.preprocess(images).to(first.device, first.dtype)
        h, w = pixels.shape[-2:]
        patch = stream.patch_size
        hidden = stream.backbone(pixel_values=pixels).last_hidden_state[:, stream.n_prefix :]
        grid = hidden.transpose(1, 2).reshape(hidden.shape[0], -1, h // patch, w // patch)
        return pool_grid(grid.float(), self.cfg.centre_fraction)

    def set_map(self, mean: np.ndarray, scale: np.ndarray, weight: np.ndarray, bias: np.ndarray) -> None:
        """Install a fitted map: standardisation (mean, scale) and the linear map (weight, bias)."""
        shapes = {"mean": (self.feature_dim,), "scale": (self.feature_dim,),
                  "weight": (self.feature_dim, self.text_dim), "bias": (self.text_dim,)}  # fmt: skip
        for name, value in (("mean", mean), ("scale", scale), ("weight", weight), ("bias", bias)):
            if tuple(np.shape(value)) != shapes[name]:
                raise ValueError(f"image-goal map {name} has shape {np.shape(value)}, expected {shapes[name]}")
        if np.any(np.asarray(scale) <= 0):
            raise ValueError("image-goal map scale must be positive")
        values = {"feature_mean": mean, "feature_scale": scale, "weight": weight, "bias": bias}
        for buffer, value in values.items():
            getattr(self, buffer).copy_(torch.as_tensor(np.asarray(value), dtype=torch.float32))

    def predict(self, features: torch.Tensor) -> torch.Tensor:
        """(B, feature_dim) pooled features -> (B, text_dim) predicted mean token states."""
        return ((features.float() - self.feature_mean) / self.feature_scale) @ self.weight + self.bias

    def embed(self, images: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Goal images -> (B, text_dim) predicted mean token states of their goal's name."""
        return self.predict(self.features(images))

    def text_features(self, image: np.ndarray | torch.Tensor) -> TextFeatures:
        """One goal image as a one-token instruction (states = the predicted mean state)."""
        return one_token_instructions(self.embed(image)[:1])

    def save_pretrained(self, directory: str | Path) -> None:
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        meta = {"config": to_dict(self.cfg), "text_dim": self.text_dim, "feature_dim": self.feature_dim}
        (out / CONFIG_NAME).write_text(json.dumps(meta, indent=2))
        names = ("feature_mean", "feature_scale", "weight", "bias")
        save_file({k: getattr(self, k).detach().contiguous() for k in names}, str(out / WEIGHTS_NAME))
        self.visual.save_pretrained(out / VISUAL_SUBDIR)

    @classmethod
    def from_pretrained(cls, directory: str | Path) -> ImageGoalMap:
        path = Path(directory)
        for name in (CONFIG_NAME, WEIGHTS_NAME):
            if not (path / name).is_file():
                raise FileNotFoundError(
                    f"image-goal map {str(path)!r} lacks {name}; fit one with `softnav train image-goals`"
                )
        meta = json.loads((path / CONFIG_NAME).read_text())
        cfg = from_dict(ImageGoalConfig, meta["config"], CONFIG_NAME)
        model = cls(VisualStream.from_pretrained(path / VISUAL_SUBDIR), cfg, int(meta["text_dim"]))
        state = load_file(str(path / WEIGHTS_NAME))
        model.set_map(*(state[k].numpy() for k in ("feature_mean", "feature_scale", "weight", "bias")))
        return model


def image_goal_dir(encoder_dir: str | Path) -> Path:
    """Where an encoder directory keeps its image-goal map."""
    return Path(encoder_dir) / SUBDIR
