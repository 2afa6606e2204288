"""Encoder speed on this machine: scene encoder ms per decision (128 entities), visual ms per frame.

Scene encoder: 32 frontiers + 96 objects (64 points each), tiny (D=256) and paper (D=768) widths;
time split into feature extraction (numpy) and the forward pass (instruction text cached, as in
an episode). Visual stream: one 640x360 frame through preprocessing, a DINOv3 ViT and the
compression head, for the tiny backbone and a ViT-B/16-sized one (random weights: speed only).
Usage: python benchmarks/encoder.py [--out FILE] [--repeats N] [--device cpu|cuda]
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from _output import emit  # benchmarks/ is on sys.path when a script runs

from softnav.encoders.config import FeatureConfig, SceneEncoderConfig, VisualConfig
from softnav.encoders.features import collate, scene_features
from softnav.encoders.scene import SceneEncoder
from softnav.encoders.text import TextEncoder
from softnav.encoders.visual import VisualStream
from softnav.geometry import MapGrid
from softnav.types import Frontier, Pose, SceneObject

SCENE_PRESETS = {
    "tiny": SceneEncoderConfig(),
    "paper": SceneEncoderConfig(embed_dim=768, num_layers=4, num_heads=12, point_hidden=128, crop_hidden=32),
}
VISUAL_PRESETS = {
    "tiny": VisualConfig(),
    "paper_vitb16": VisualConfig(
        hidden_size=768,
        num_layers=12,
        num_heads=12,
        intermediate_size=3072,
        patch_size=16,
        num_register_tokens=4,
        image_height=320,
        image_width=192,
        compression_channels=512,
        compression_blocks=2,
        lm_width=2048,
    ),
}


def _entities(rng: np.random.Generator, n_frontiers: int, n_objects: int, pose: Pose, feats: FeatureConfig):
    frontiers, objects = [], []
    for i in range(n_frontiers):
        wp = np.array([rng.uniform(-8, 8), 0.0, rng.uniform(-8, 8)])
        frontiers.append(Frontier(i, wp, wp + 0.2, float(rng.uniform(0.5, 3)), float(rng.uniform(0.5, 6))))
    for i in range(n_objects):
        c = np.array([rng.uniform(-8, 8), 0.5, rng.uniform(-8, 8)])
        pts = (c + rng.normal(0, 0.3, (200, 3))).astype(np.float32)
        cols = rng.integers(0, 256, (200, 3), dtype=np.uint8)
        objects.append(SceneObject(i, i + 1, pts, cols, pts.min(0), pts.max(0)))
    grid = MapGrid.centered(np.asarray(pose.position), 0.05, 640)
    maps = np.stack([rng.random(grid.shape) < 0.2, rng.random(grid.shape) < 0.6])
    assert maps.shape[0] == feats.crop_channels
    return frontiers, objects, maps, grid


@torch.no_grad()
def _forward(model: SceneEncoder, batch: object, instruction: str) -> object:
    return model(batch, model.text_features([instruction]))


def _time_ms(fn: Callable[[], object], repeats: int, sync: Callable[[], None]) -> float:
    fn()
    sync()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - start) * 1000.0)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (1 is stable on a shared box)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    pose = Pose((0.0, 0.0, 0.0), 0.4)
    text = TextEncoder()
    result: dict[str, object] = {
        "device": str(device), "torch_threads": torch.get_num_threads(),
        "entities": {"frontiers": 32, "objects": 96}, "repeats": args.repeats, "scene": {}, "visual": {},
    }  # fmt: skip
    instruction = "find the toilet"
    for name, cfg in SCENE_PRESETS.items():
        frontiers, objects, maps, grid = _entities(rng, 32, 96, pose, cfg.features)
        model = SceneEncoder(cfg, text).to(device).eval()
        text.encode_features([instruction])  # cached, as during an episode
        feats = scene_features(frontiers, objects, maps, grid, pose, cfg.features)
        batch = collate([feats]).to(device)
        extract = functools.partial(scene_features, frontiers, objects, maps, grid, pose, cfg.features)
        forward = functools.partial(_forward, model, batch, instruction)
        t_feat = _time_ms(extract, args.repeats, sync)
        t_fwd = _time_ms(forward, args.repeats, sync)
        result["scene"][name] = {
            "embed_dim": cfg.embed_dim, "params_m": round(sum(p.numel() for p in model.parameters()) / 1e6, 3),
            "features_ms": round(t_feat, 2), "forward_ms": round(t_fwd, 2), "ms_per_decision": round(t_feat + t_fwd, 2),
        }  # fmt: skip
    frame = rng.integers(0, 256, (640, 360, 3), dtype=np.uint8)
    for name, vcfg in VISUAL_PRESETS.items():
        stream = VisualStream(vcfg).to(device)
        t_frame = _time_ms(functools.partial(stream.encode_frames, frame), args.repeats, sync)
        result["visual"][name] = {
            "input": f"{vcfg.image_height}x{vcfg.image_width}", "lm_width": vcfg.lm_width,
            "params_m": round(sum(p.numel() for p in stream.parameters()) / 1e6, 3), "ms_per_frame": round(t_frame, 2),
        }  # fmt: skip
    emit(result, args.out)


if __name__ == "__main__":
    main()
