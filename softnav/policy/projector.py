"""The scene-token projector: one encoder query (768-d) becomes one LM input vector (paper eq. 2).

Kept as small as LLaVA's builder: a config string names the shape, the widths follow from the
input and output widths. ``mlp2x_gelu_ln`` is the paper's
``LayerNorm(W2 · GELU(W1 · q + b1) + b2)`` with the hidden width at the midpoint of
``linspace(in, out, 3)`` (768 → 1408 → 2048, about 4M parameters).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from softnav.policy.config import ProjectorConfig

_KIND = re.compile(r"(?:linear|mlp(?P<depth>[1-9])x_gelu)(?P<ln>_ln)?")
CONFIG_NAME = "projector_config.json"
WEIGHTS_NAME = "projector.safetensors"


def parse_kind(kind: str) -> tuple[int, bool]:
    """(number of linear layers, final LayerNorm?) of a projector config string."""
    match = _KIND.fullmatch(kind)
    if match is None:
        raise ValueError(
            f"projector kind {kind!r} is not understood; expected 'linear', 'linear_ln',"
            " 'mlp{N}x_gelu' or 'mlp{N}x_gelu_ln' (e.g. 'mlp2x_gelu_ln')"
        )
    depth = int(match.group("depth")) if match.group("depth") else 1
    return depth, match.group("ln") is not None


def layer_widths(in_dim: int, out_dim: int, depth: int) -> list[int]:
    """Widths from `in_dim` to `out_dim` evenly spaced (linspace), so 2 layers meet at the midpoint."""
    return [round(v) for v in np.linspace(in_dim, out_dim, depth + 1)]


class Projector(nn.Module):
    """Linear layers with GELU between them and an optional LayerNorm on the output."""

    def __init__(self, in_dim: int, out_dim: int, kind: str = "mlp2x_gelu_ln") -> None:
        super().__init__()
        if in_dim <= 0 or out_dim <= 0:
            raise ValueError(f"projector widths must be positive, got in_dim={in_dim}, out_dim={out_dim}")
        depth, use_ln = parse_kind(kind)
        self.in_dim, self.out_dim, self.kind = in_dim, out_dim, kind
        widths = layer_widths(in_dim, out_dim, depth)
        layers: list[nn.Module] = []
        for i in range(depth):
            if i > 0:
                layers.append(nn.GELU())
            layers.append(nn.Linear(widths[i], widths[i + 1]))
        self.mlp = nn.Sequential(*layers)
        self.norm = nn.LayerNorm(out_dim) if use_ln else nn.Identity()

    def forward(self, queries: torch.Tensor) -> torch.Tensor:
        if queries.shape[-1] != self.in_dim:
            raise ValueError(f"projector expects inputs of width {self.in_dim}, got shape {tuple(queries.shape)}")
        first = self.mlp[0]
        return self.norm(self.mlp(queries.to(device=first.weight.device, dtype=first.weight.dtype)))

    def save_pretrained(self, directory: str | Path) -> None:
        """Write the config as JSON and the weights as safetensors (never pickle)."""
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        (out / CONFIG_NAME).write_text(json.dumps({"kind": self.kind, "in_dim": self.in_dim, "out_dim": self.out_dim}))
        save_file({k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}, str(out / WEIGHTS_NAME))

    @classmethod
    def from_pretrained(cls, directory: str | Path) -> Projector:
        path = Path(directory)
        if not (path / CONFIG_NAME).is_file() or not (path / WEIGHTS_NAME).is_file():
            raise FileNotFoundError(f"{path} holds no projector: expected {CONFIG_NAME} and {WEIGHTS_NAME}")
        config = json.loads((path / CONFIG_NAME).read_text())
        projector = cls(int(config["in_dim"]), int(config["out_dim"]), str(config["kind"]))
        projector.load_state_dict(load_file(str(path / WEIGHTS_NAME)))
        return projector


def build_projector(cfg: ProjectorConfig) -> Projector:
    """The projector a config names (LLaVA's `build_vision_projector`, in one line)."""
    return Projector(cfg.in_dim, cfg.out_dim, cfg.kind)
