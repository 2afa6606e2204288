"""Per-decision latency of the SoftNav agent, by part, on a synthetic but full-size decision.

The decision: `--frontiers` + `--objects` entities (default 32 + 96 = 128, the paper's token
count), a full visual memory (`visual.memory_frames`: tiny 4 frames, 60 tokens; paper 16, 240),
a random occupancy map, sensor-sized RGB frames.
Weights are random (`SoftNavPolicy.random`): latency does not depend on training. Decoding is
constrained (a well-formed coordinate, then the delimiter), so the answer length is realistic.

    python benchmarks/latency.py                                 # tiny preset, this CPU
    python benchmarks/latency.py --preset paper --device cuda    # paper sizes, bf16 LM, on a GPU

The default precision is the preset's `runtime.precision` (auto: bf16 where the device has it).
With `--compare` (default) the old path (fp32, LoRA unmerged, a forward for every token, the LM's
own forward for each decoding step) runs on the same weights and inputs, interleaved decision by decision, and
`speedup` gives old / new per part; `--old-path KEY=VALUE` sets the old path to compare against.

Reported (seconds, median over `--decisions` timed decisions after `--warmup`): visual per frame,
scene encoder, selector, prompt building, projector (inside the agent, and alone over the same
tokens: the paper's 0.07 ms), injection, LM prefill, LM decode (and per token), LM total (the
paper's ~0.49 s "VLM inference" on an RTX 4090), the decision total (`total_s`, visual excluded)
and `decision_with_visual_s` (encoder + visual + projector + LM + snap, no rendering). Caveat for the paper
preset: the tokenizer is this project's small BPE, not Qwen's, so the text part of the prompt has
a different token count (printed as `prompt_tokens`). The last line of output is one JSON object.
"""

from __future__ import annotations

import argparse
import math
import os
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
from softnav.runtime import bf16_support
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


# The decision as it ran before `runtime.precision`, forced-token skipping, lean decoding steps and
# the map-bounded answer grammar (same weights, same inputs); `--old-path` compares against another.
OLD_PATH = [
    "runtime.precision=fp32", "decision.skip_forced_tokens=false", "decision.lean_decode=false",
    "decision.integer_digits=3", "decision.merge_lora=false",
]  # fmt: skip


def _summary(timings: list[DecisionTiming], frames: int) -> dict[str, Any]:
    per_frame = [t.visual / max(t.visual_frames, 1) for t in timings]
    last = timings[-1]
    return {
        "scene_tokens": last.scene_tokens,
        "visual_tokens": last.visual_tokens,
        "prompt_tokens": last.prompt_tokens,
        "decode_tokens": last.decode_tokens,
        "visual_per_frame_s": _median(per_frame),
        "visual_per_decision_s": _median(per_frame) * frames,
        **{f"{name}_s": _median([getattr(t, name) for t in timings]) for name in PARTS},
        # the decision as the issue counts it: encoder + visual + projector + LM + snap (no rendering)
        "decision_with_visual_s": _median([t.total + t.visual for t in timings]),
        "lm_total_s": _median([t.lm_prefill + t.lm_decode for t in timings]),
        "lm_decode_per_token_s": _median([t.lm_decode / max(t.decode_tokens - 1, 1) for t in timings]),
    }


def measure(args: argparse.Namespace) -> dict[str, Any]:
    overrides = [f"decision.constrained={str(args.constrained).lower()}", *args.set]
    if args.selector_k:
        overrides += ["selector.enabled=true", f"selector.k={args.selector_k}"]
    old_path = args.old_path or OLD_PATH
    paths = {"new": overrides} | ({"old": [*overrides, *old_path]} if args.compare else {})
    agents: dict[str, SoftNavAgent] = {}
    build_s = 0.0
    for name, path_overrides in paths.items():
        cfg = load_config(args.preset, path_overrides, seed=args.seed)
        start = time.perf_counter()
        policy = SoftNavPolicy.random(cfg, args.interface, device=args.device)  # same seeds: same weights
        build_s = build_s or time.perf_counter() - start
        agents[name] = SoftNavAgent(policy, cfg, args.interface)
    cfg = load_config(args.preset, overrides, seed=args.seed)
    view = synthetic_view(cfg, args.frontiers, args.objects, args.seed)
    rng = np.random.default_rng(args.seed)
    frames = [synthetic_frame(cfg, rng) for _ in range(cfg.visual.memory_frames)]

    timings: dict[str, list[DecisionTiming]] = {name: [] for name in agents}
    answers: dict[str, str] = {}
    for index in range(args.warmup + args.decisions):
        for name, agent in agents.items():  # interleaved, so both paths see the same machine load
            agent.reset()
            for frame in frames:
                agent.observe(frame)
            answers[name] = agent.decide(view).raw_output
            timing = agent.last_timing
            if index >= args.warmup and timing is not None:
                timings[name].append(timing)

    new = agents["new"]
    result: dict[str, Any] = {
        "preset": args.preset,
        "device": str(new.policy.device),
        "device_name": torch.cuda.get_device_name(0)
        if new.policy.device.type == "cuda"
        else (platform.processor() or platform.machine()),
        "precision": str(new.dtype).removeprefix("torch."),
        "bf16_support": bf16_support(new.policy.device)[1],
        "lm_dtype": cfg.lm.dtype,
        "skip_forced_tokens": cfg.decision.skip_forced_tokens,
        "interface": args.interface,
        "torch_threads": torch.get_num_threads(),
        "load_average_1min": round(os.getloadavg()[0], 2),  # other jobs on the machine make figures noisy
        "decisions_timed": len(timings["new"]),
        "entities": args.frontiers + args.objects,
        **_summary(timings["new"], len(frames)),
        "projector_alone_s": projector_alone(new, args.frontiers + args.objects, cfg.projector.in_dim),
        "build_s": build_s,
        "paper_reference": {"projector_s": 0.00007, "vlm_s": 0.49, "scene_encoder_s": 0.45, "gpu": "RTX 4090"},
    }
    if "old" in agents:
        old = _summary(timings["old"], len(frames))
        result["old_path"] = {"overrides": old_path, **old}
        result["old_answer"], result["new_answer"] = answers["old"], answers["new"]
        result["speedup"] = {
            key.removesuffix("_s"): round(old[key] / result[key], 2) if result[key] else None
            for key in ("decision_with_visual_s", "total_s", "visual_per_decision_s", "encoder_s", "lm_prefill_s",
                        "lm_decode_s")
        }  # fmt: skip
    return result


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
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    parser.add_argument(
        "--compare", action=argparse.BooleanOptionalAction, default=True,
        help=f"also time the old path ({' '.join(OLD_PATH)}) in the same run, interleaved",
    )  # fmt: skip
    parser.add_argument(
        "--old-path", action="append", default=[], metavar="KEY=VALUE",
        help="the old path's overrides instead of the default ones (e.g. decision.lean_decode=false alone)",
    )  # fmt: skip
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
