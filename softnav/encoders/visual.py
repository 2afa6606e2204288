"""The visual stream (paper §III-A, after AstraNav): N_v = 15 tokens per frame, K = 16 frames.

AstraNav's code is not public, so this is our design of what the paper describes:

1. Preprocessing (no torchvision): the (H, W, 3) uint8 frame becomes float in [0, 1], is resized
   with `torch.nn.functional.interpolate` (bilinear, antialiased) to `image_height x image_width`,
   then ImageNet-normalised.
2. A frozen DINOv3 ViT (transformers' `DINOv3ViTModel`) gives a patch grid of
   (image_height / p) x (image_width / p) features; the CLS and register tokens are dropped.
3. `CompressionHead`: PixelUnshuffle(2) folds each 2x2 patch block into channels (4C), a 1x1
   conv reduces to `compression_channels`, then residual 3x3 conv blocks mix neighbours. The
   grid halves in each direction.
4. `PatchMerger` (Qwen2-VL's merger, on a grid): each 2x2 block of the compressed grid is
   concatenated (4 x channels), adaptive-average-pooled to `token_rows x token_cols` = 5 x 3
   (portrait frames are taller than wide), LayerNorm'd and sent through an MLP to the LM width.
   With the presets the pooling is the identity: tiny 160x96 / patch 8 and paper 320x192 /
   patch 16 both give a 20x12 patch grid -> 10x6 -> 5x3. Other sizes still give exactly 15
   tokens (grids not divisible by 4 are edge-padded first).

The paper calls these tokens training-free: nothing here is trained by the SoftNav trainers. The
head starts from a seeded orthogonal initialisation, so it is a fixed, distance-preserving
projection of DINOv3 features; its weights are saved with `save_pretrained` so a run is
reproducible, and the LM-side projector/LoRA learn to read it.
`VisualMemory` keeps the last K frames' tokens: (15 K, D) = (240, D) when full.
"""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn
from torch.nn import functional as F

from softnav._configbase import from_dict, to_dict
from softnav.encoders.config import VisualConfig

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
CONFIG_NAME = "visual_config.json"
WEIGHTS_NAME = "visual.safetensors"


def preprocess_frames(frames: np.ndarray | torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(B, H, W, 3) or (H, W, 3) uint8 RGB -> (B, 3, height, width) ImageNet-normalised float."""
    x = torch.as_tensor(np.asarray(frames)) if not isinstance(frames, torch.Tensor) else frames
    if x.ndim == 3:
        x = x.unsqueeze(0)
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"frames must be (B, H, W, 3) or (H, W, 3) RGB, got shape {tuple(x.shape)}")
    if x.dtype != torch.uint8:
        raise ValueError(f"frames must be uint8 RGB, got dtype {x.dtype}")
    x = x.permute(0, 3, 1, 2).float() / 255.0
    if x.shape[-2:] != (height, width):
        x = F.interpolate(x, size=(height, width), mode="bilinear", align_corners=False, antialias=True)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (x - mean) / std


class _ResidualConv(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.norm = nn.GroupNorm(1, channels)
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.gelu(self.conv1(self.norm(x))))


def _pad_to_multiple(grid: torch.Tensor, multiple: int) -> torch.Tensor:
    pad_h = (-grid.shape[-2]) % multiple
    pad_w = (-grid.shape[-1]) % multiple
    if pad_h or pad_w:
        grid = F.pad(grid, (0, pad_w, 0, pad_h), mode="replicate")
    return grid


class CompressionHead(nn.Module):
    """PixelUnshuffle(2) + 1x1 reduction + residual conv blocks on the patch grid."""

    def __init__(self, in_channels: int, channels: int, blocks: int) -> None:
        super().__init__()
        self.unshuffle = nn.PixelUnshuffle(2)
        self.reduce = nn.Conv2d(4 * in_channels, channels, 1)
        self.blocks = nn.Sequential(*[_ResidualConv(channels) for _ in range(blocks)])

    def forward(self, grid: torch.Tensor) -> torch.Tensor:
        return self.blocks(self.reduce(self.unshuffle(_pad_to_multiple(grid, 2))))


class PatchMerger(nn.Module):
    """2x2 merge, adaptive pool to rows x cols, LayerNorm + MLP to the LM width."""

    def __init__(self, channels: int, out_dim: int, rows: int, cols: int) -> None:
        super().__init__()
        self.unshuffle = nn.PixelUnshuffle(2)
        self.pool = nn.AdaptiveAvgPool2d((rows, cols))
        self.norm = nn.LayerNorm(4 * channels)
        self.mlp = nn.Sequential(nn.Linear(4 * channels, out_dim), nn.GELU(), nn.Linear(out_dim, out_dim))

    def forward(self, grid: torch.Tensor) -> torch.Tensor:
        merged = self.pool(self.unshuffle(_pad_to_multiple(grid, 2)))  # (B, 4C, rows, cols)
        tokens = merged.flatten(2).transpose(1, 2)  # (B, rows * cols, 4C), row-major
        return self.mlp(self.norm(tokens))


def _build_backbone(cfg: VisualConfig) -> nn.Module:
    from transformers import DINOv3ViTConfig, DINOv3ViTModel

    if cfg.backbone_path is not None:
        path = Path(cfg.backbone_path)
        if not (path / "config.json").is_file():
            raise FileNotFoundError(f"visual backbone_path {str(path)!r} has no config.json; expected a DINOv3 dir")
        return DINOv3ViTModel.from_pretrained(str(path), local_files_only=True)
    config = DINOv3ViTConfig(
        hidden_size=cfg.hidden_size,
        num_hidden_layers=cfg.num_layers,
        num_attention_heads=cfg.num_heads,
        intermediate_size=cfg.intermediate_size,
        patch_size=cfg.patch_size,
        num_register_tokens=cfg.num_register_tokens,
        image_size=max(cfg.image_height, cfg.image_width),
    )
    return DINOv3ViTModel(config)


def _check_config(cfg: VisualConfig) -> None:
    for name in ("image_height", "image_width", "lm_width", "token_rows", "token_cols", "memory_frames"):
        if getattr(cfg, name) <= 0:
            raise ValueError(f"visual config {name} must be positive, got {getattr(cfg, name)}")


class VisualStream(nn.Module):
    """Frame -> (15, lm_width) tokens. Everything is frozen (the paper's tokens are training-free)."""

    def __init__(self, cfg: VisualConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or VisualConfig()
        _check_config(self.cfg)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.cfg.seed)
            self.backbone = _build_backbone(self.cfg)
            width = int(self.backbone.config.hidden_size)
            self.patch_size = int(self.backbone.config.patch_size)
            self.n_prefix = 1 + int(self.backbone.config.num_register_tokens)
            self.compression = CompressionHead(width, self.cfg.compression_channels, self.cfg.compression_blocks)
            self.merger = PatchMerger(
                self.cfg.compression_channels, self.cfg.lm_width, self.cfg.token_rows, self.cfg.token_cols
            )
            for module in (self.compression, self.merger):
                for param in module.parameters():
                    if param.ndim >= 2:  # weights; biases and norms keep their defaults
                        nn.init.orthogonal_(param.view(param.shape[0], -1))
        self.requires_grad_(False)
        self.eval()

    @property
    def tokens_per_frame(self) -> int:
        return self.cfg.token_rows * self.cfg.token_cols

    def preprocess(self, frames: np.ndarray | torch.Tensor) -> torch.Tensor:
        return preprocess_frames(frames, self.cfg.image_height, self.cfg.image_width)

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """(B, 3, h, w) normalised pixels -> (B, 15, lm_width)."""
        h, w = pixel_values.shape[-2:]
        if h % self.patch_size or w % self.patch_size:
            raise ValueError(f"image size {h}x{w} is not a multiple of the backbone patch size {self.patch_size}")
        hidden = self.backbone(pixel_values=pixel_values).last_hidden_state[:, self.n_prefix :]
        grid = hidden.transpose(1, 2).reshape(hidden.shape[0], -1, h // self.patch_size, w // self.patch_size)
        return self.merger(self.compression(grid))

    @torch.no_grad()
    def encode_frames(self, frames: np.ndarray | torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) or (H, W, 3) uint8 RGB -> (B, 15, lm_width), in the weights' dtype."""
        first = next(self.parameters())
        return self(self.preprocess(frames).to(first.device, first.dtype))

    def save_pretrained(self, directory: str | Path) -> None:
        """Config JSON + safetensors; the backbone is saved only when it is not a local checkpoint."""
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        (out / CONFIG_NAME).write_text(json.dumps(to_dict(self.cfg), indent=2))
        state = {k: v.contiguous() for k, v in self.state_dict().items()}
        if self.cfg.backbone_path is not None:
            state = {k: v for k, v in state.items() if not k.startswith("backbone.")}
        save_file(state, str(out / WEIGHTS_NAME))

    @classmethod
    def from_pretrained(cls, directory: str | Path) -> VisualStream:
        path = Path(directory)
        for name in (CONFIG_NAME, WEIGHTS_NAME):
            if not (path / name).is_file():
                raise FileNotFoundError(f"visual stream checkpoint {str(path)!r} lacks {name}")
        cfg = from_dict(VisualConfig, json.loads((path / CONFIG_NAME).read_text()), "visual_config")
        stream = cls(cfg)
        missing, unexpected = stream.load_state_dict(load_file(str(path / WEIGHTS_NAME)), strict=False)
        missing = [k for k in missing if not (cfg.backbone_path is not None and k.startswith("backbone."))]
        if missing or unexpected:
            raise ValueError(f"visual checkpoint {str(path)!r}: missing keys {missing}, unexpected keys {unexpected}")
        return stream


class VisualMemory:
    """Rolling buffer of the last K frames' tokens; `tokens()` is oldest first."""

    def __init__(self, capacity: int = 16) -> None:
        if capacity <= 0:
            raise ValueError(f"VisualMemory capacity must be positive, got {capacity}")
        self.capacity = capacity
        self._frames: deque[torch.Tensor] = deque(maxlen=capacity)

    def push(self, tokens: torch.Tensor) -> None:
        """Add one frame's (N_v, D) tokens (a (1, N_v, D) batch is accepted too)."""
        if tokens.ndim == 3 and tokens.shape[0] == 1:
            tokens = tokens[0]
        if tokens.ndim != 2:
            raise ValueError(f"VisualMemory.push expects one frame's (N_v, D) tokens, got shape {tuple(tokens.shape)}")
        if self._frames and tokens.shape != self._frames[0].shape:
            raise ValueError(f"frame tokens {tuple(tokens.shape)} differ from earlier {tuple(self._frames[0].shape)}")
        self._frames.append(tokens.detach())

    def tokens(self) -> torch.Tensor:
        """(T, D) with T = N_v x frames held (240 when 16 frames of 15 are held)."""
        if not self._frames:
            raise ValueError("VisualMemory is empty: push a frame before reading tokens")
        return torch.cat(list(self._frames), dim=0)

    def reset(self) -> None:
        self._frames.clear()

    def __len__(self) -> int:
        return len(self._frames)


class FrameMemory:
    """The visual memory of an agent: the last K frames, encoded only when their tokens are read.

    A frame that leaves the memory before any decision reads it is never encoded, and the rest go
    through the stream in one batch, so a decision every 30 steps costs K frames, not 30. The
    tokens are those of encoding every frame as it arrives (the stream is frozen and per-frame).
    """

    def __init__(self, stream: VisualStream, capacity: int) -> None:
        self.stream = stream
        self.memory = VisualMemory(capacity)
        self._pending: deque[np.ndarray] = deque(maxlen=capacity)

    def add(self, rgb: np.ndarray) -> None:
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"frame.rgb must be an (H, W, 3) uint8 image, got {rgb.dtype} {rgb.shape}")
        self._pending.append(rgb)

    @torch.no_grad()
    def flush(self) -> int:
        """Encode the frames added since the last read; returns how many were encoded."""
        count = len(self._pending)
        if count:
            for tokens in self.stream.encode_frames(np.stack(self._pending)):
                self.memory.push(tokens)
            self._pending.clear()
        return count

    def tokens(self) -> torch.Tensor | None:
        """(T, D) tokens of the frames held, oldest first; None before the first frame."""
        self.flush()
        return self.memory.tokens() if len(self.memory) else None

    def reset(self) -> None:
        self.memory.reset()
        self._pending.clear()
