"""fp32 against bf16 matrix products at a preset LM's shapes, on this CPU: what `runtime.precision=auto` decides by.

`auto` picks bf16 only where the CPU reports AMX-BF16 or AVX512-BF16 (`softnav.runtime`). This
measures why: for each projection of the preset's LM (q/k/v/o, gate/up/down), one
`torch.nn.functional.linear` over a prompt's worth of positions (`--positions`, a prefill or a
training micro-batch) and over one position (a decoding step), in fp32 and in bf16, with
`--threads` torch threads. Where bf16 is emulated (no such flags) its products run many times
slower than fp32; where it is native they run several times faster over many positions.

    python benchmarks/precision.py [--preset tiny] [--positions 1524] [--threads 1] [--out FILE]

The last line of output is one JSON object with the figures (median ms and GFLOP/s per shape, and
the bf16/fp32 time ratio summed over the shapes).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Any

import torch
from _output import emit  # benchmarks/ is on sys.path when a script runs

from softnav.config import load_config
from softnav.runtime import bf16_support


def lm_shapes(preset: str) -> dict[str, tuple[int, int]]:
    """(in, out) features of each kind of projection in the preset's LM."""
    lm = load_config(preset).lm
    head_dim = lm.hidden_size // lm.num_heads
    return {
        "q_proj": (lm.hidden_size, lm.hidden_size),
        "k_proj/v_proj": (lm.hidden_size, lm.num_kv_heads * head_dim),
        "o_proj": (lm.hidden_size, lm.hidden_size),
        "gate_proj/up_proj": (lm.hidden_size, lm.intermediate_size),
        "down_proj": (lm.intermediate_size, lm.hidden_size),
    }


def time_linear(positions: int, fan_in: int, fan_out: int, dtype: torch.dtype, seconds: float) -> float:
    """Median seconds of one `linear` of `positions` rows through a (fan_out, fan_in) weight."""
    x = torch.randn(positions, fan_in).to(dtype)
    weight = torch.randn(fan_out, fan_in).to(dtype)
    for _ in range(3):
        torch.nn.functional.linear(x, weight)
    times: list[float] = []
    deadline = time.perf_counter() + seconds
    while len(times) < 5 or (time.perf_counter() < deadline and len(times) < 1000):
        start = time.perf_counter()
        torch.nn.functional.linear(x, weight)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def measure(args: argparse.Namespace) -> dict[str, Any]:
    torch.set_num_threads(args.threads)
    supported, why = bf16_support("cpu")
    result: dict[str, Any] = {
        "preset": args.preset, "threads": torch.get_num_threads(), "bf16_native": supported, "bf16_why": why,
        "shapes": {},
    }  # fmt: skip
    totals = {(rows, name): 0.0 for rows in ("many", "one") for name in ("fp32", "bf16")}
    for shape, (fan_in, fan_out) in lm_shapes(args.preset).items():
        entry: dict[str, Any] = {"in": fan_in, "out": fan_out}
        for rows, positions in (("many", args.positions), ("one", 1)):
            for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
                seconds = time_linear(positions, fan_in, fan_out, dtype, args.seconds)
                totals[(rows, name)] += seconds
                entry[f"{name}_{rows}_ms"] = round(seconds * 1e3, 4)
                entry[f"{name}_{rows}_gflops"] = round(2 * positions * fan_in * fan_out / seconds / 1e9, 2)
        result["shapes"][shape] = entry
    result["positions"] = args.positions
    result["bf16_over_fp32_time_many_positions"] = round(totals[("many", "bf16")] / totals[("many", "fp32")], 2)
    result["bf16_over_fp32_time_one_position"] = round(totals[("one", "bf16")] / totals[("one", "fp32")], 2)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--positions", type=int, default=1524, help="rows of the many-position product (4 x 381)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (an evaluation worker has one)")
    parser.add_argument("--seconds", type=float, default=0.5, help="time spent on each shape and precision")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    emit(measure(args), args.out)


if __name__ == "__main__":
    main()
