"""Per-decision latency of the SoftNav agent, by part, on a synthetic but full-size decision.

The decision: `--frontiers` + `--objects` entities (default 32 + 96 = 128, the paper's token
count), a 16-frame visual memory (240 tokens), a random occupancy map, sensor-sized RGB frames.
Weights are random (`SoftNavPolicy.random`): latency does not depend on training. Decoding is
constrained (a well-formed coordinate, then the delimiter), so the answer length is realistic.

    python benchmarks/latency.py                                 # tiny preset, this CPU
    python benchmarks/latency.py --preset paper --device cuda    # paper sizes, bf16 LM, on a GPU

Reported (seconds, median over `--decisions` timed decisions after `--warmup`): visual per frame,
scene encoder, selector, prompt building, projector (inside the agent, and alone over the same
tokens: the paper's 0.07 ms), injection, LM prefill, LM decode (and per token), LM total (the
paper's ~0.49 s "VLM inference" on an RTX 4090), and the decision total. Caveat for the paper
preset: the tokenizer is this project's small BPE, not Qwen's, so the text part of the prompt has
a different token count (printed as `prompt_tokens`). The last line of output is one JSON object.
"""

from __future__ import annotations

import argparse
import math
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _output import emit  # benchmarks/ is on sys.path when a script runs

from softnav.config import load_config
from softnav.geometry import EpisodeFrame, MapGrid
from softnav.mapping.occupancy import OccupancyMap
from softnav.policy.policy import SoftNavPolicy
from softnav.policy.protocol import AgentView
from softnav.policy.softnav_agent import DecisionTiming, SoftNavAgent
from softnav.types import Frame, Frontier, SceneObject

PARTS = ("encoder", "selector", "prompt", "projector", "injection", "lm_prefill", "lm_decode", "snap", "total")


def synthetic_view(cfg: Any, n_frontiers: int, n_objects: int, seed: int) -> AgentView:
    """A decision with the given entity counts around an agent at the map centre."""
    rng = np.random.default_rng(seed)
    position = np.array([0.0, 0.0, 0.0])
    grid = MapGrid.centered(position, cfg.mapping.resolution, cfg.mapping.size_cells)
    explored = rng.random(grid.shape) < 0.5
    obstacle = (rng.random(grid.shape) < 0.05) & ~explored
    occupancy = OccupancyMap.from_arrays(cfg.mapping, grid, 0.0, explored, obstacle)
    frontiers = []
    for i in range(n_frontiers):
        angle, radius = rng.uniform(-math.pi, math.pi), rng.uniform(1.0, 8.0)
        waypoint = np.array([radius * math.sin(angle), 0.0, -radius * math.cos(angle)])
        frontiers.append(
            Frontier(
                i, waypoint, waypoint + rng.normal(0, 0.2, 3), float(rng.uniform(0.5, 3)), float(rng.uniform(1, 9))
            )
        )
    objects = []
    points_per_object = cfg.scene_encoder.features.points_per_object
    for i in range(n_objects):
        center = np.array([rng.uniform(-8, 8), rng.uniform(0.2, 1.5), rng.uniform(-8, 8)])
        size = rng.uniform(0.2, 1.2, 3)
        points = (center + rng.uniform(-0.5, 0.5, (points_per_object, 3)) * size).astype(np.float32)
        colors = rng.integers(0, 256, (points_per_object, 3), dtype=np.uint8)
        objects.append(SceneObject(i, i + 1, points, colors, center - size / 2, center + size / 2, 3, 500, 0, 10))
    return AgentView(
        step=0,
        decision_index=0,
        instruction="toilet",
        position=position,
        yaw=0.0,
        frame=EpisodeFrame((0.0, 0.0, 0.0), 0.0),
        occupancy=occupancy,
        frontiers=frontiers,
        objects=objects,
        recent_frames=[],
    )


def synthetic_frame(cfg: Any, rng: np.random.Generator) -> Frame:
    h, w = cfg.sim.height, cfg.sim.width
    return Frame(
        rgb=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        depth=rng.uniform(0.5, 5.0, (h, w)).astype(np.float32),
        semantic=None,
        camera_to_world=np.eye(4),
        hfov=math.radians(cfg.sim.hfov_deg),
    )


def _median(values: list[float]) -> float:
    return float(statistics.median(values)) if values else 0.0


def projector_alone(agent: SoftNavAgent, n_tokens: int, width: int, repeats: int = 100) -> float:
    """Median seconds of the projector over `n_tokens` queries by itself (synchronised on CUDA)."""
    projector = agent.policy.projector
    if projector is None:
        return 0.0
    device = agent.policy.device
    queries = torch.randn(n_tokens, width, device=device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    times = []
    with torch.no_grad():
        for _ in range(repeats + 10):
            sync()
            start = time.perf_counter()
            projector(queries)
            sync()
            times.append(time.perf_counter() - start)
    return _median(times[10:])


def measure(args: argparse.Namespace) -> dict[str, Any]:
    overrides = [f"decision.constrained={str(args.constrained).lower()}"]
    if args.selector_k:
        overrides += ["selector.enabled=true", f"selector.k={args.selector_k}"]
    cfg = load_config(args.preset, overrides, seed=args.seed)
    start = time.perf_counter()
    policy = SoftNavPolicy.random(cfg, args.interface, device=args.device)
    build_s = time.perf_counter() - start
    agent = SoftNavAgent(policy, cfg, args.interface)
    view = synthetic_view(cfg, args.frontiers, args.objects, args.seed)
    rng = np.random.default_rng(args.seed)
    frames = [synthetic_frame(cfg, rng) for _ in range(cfg.visual.memory_frames)]

    timings: list[DecisionTiming] = []
    per_frame: list[float] = []
    for index in range(args.warmup + args.decisions):
        agent.reset()
        for frame in frames:
            agent.observe(frame)
        agent.decide(view)
        timing = agent.last_timing
        if index >= args.warmup and timing is not None:
            timings.append(timing)
            per_frame.append(timing.visual / max(timing.visual_frames, 1))

    last = timings[-1]
    parts = {f"{name}_s": _median([getattr(t, name) for t in timings]) for name in PARTS}
    lm_total = _median([t.lm_prefill + t.lm_decode for t in timings])
    decode_per_token = _median([t.lm_decode / max(t.decode_tokens - 1, 1) for t in timings])
    return {
        "preset": args.preset,
        "device": str(policy.device),
        "device_name": torch.cuda.get_device_name(0)
        if policy.device.type == "cuda"
        else (platform.processor() or platform.machine()),
        "lm_dtype": cfg.lm.dtype,
        "interface": args.interface,
        "torch_threads": torch.get_num_threads(),
        "decisions_timed": len(timings),
        "entities": args.frontiers + args.objects,
        "scene_tokens": last.scene_tokens,
        "visual_tokens": last.visual_tokens,
        "prompt_tokens": last.prompt_tokens,
        "decode_tokens": last.decode_tokens,
        "visual_per_frame_s": _median(per_frame),
        "visual_per_decision_s": _median(per_frame) * len(frames),
        **parts,
        "lm_total_s": lm_total,
        "lm_decode_per_token_s": decode_per_token,
        "projector_alone_s": projector_alone(agent, args.frontiers + args.objects, cfg.projector.in_dim),
        "build_s": build_s,
        "paper_reference": {"projector_s": 0.00007, "vlm_s": 0.49, "scene_encoder_s": 0.45, "gpu": "RTX 4090"},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--interface", default="soft", choices=("soft", "text-hint", "rich-text"))
    parser.add_argument("--frontiers", type=int, default=32)
    parser.add_argument("--objects", type=int, default=96)
    parser.add_argument("--decisions", type=int, default=5, help="timed decisions")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--selector-k", type=int, default=0, help="enable the token selector with this K")
    parser.add_argument("--constrained", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.frontiers < 0 or args.objects < 0 or args.frontiers + args.objects == 0:
        parser.error("--frontiers and --objects must be >= 0 and not both 0")
    if args.decisions < 1 or args.warmup < 0:
        parser.error("--decisions must be >= 1 and --warmup >= 0")
    torch.set_num_threads(args.threads)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        result: dict[str, Any] = {"preset": args.preset, "device": args.device, "skipped": True,
                                  "reason": "no CUDA device is available on this machine"}  # fmt: skip
    else:
        result = measure(args)
    emit(result, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
