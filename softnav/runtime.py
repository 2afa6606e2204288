"""Where and in which precision the neural parts run: `runtime.precision` (auto | fp32 | bf16).

One setting for the LM (SFT training and decoding), the scene encoder and the visual stream.
``auto`` picks bf16 on CUDA and on a CPU that does bf16 matrix products in hardware (AMX-BF16 or
AVX512-BF16 in its flags), fp32 elsewhere: on a CPU without them bf16 is emulated and slower
than fp32. The choice is said once per process, with the reason.

How each part uses it:

* inference (the SoftNav agents, the encoder agents): the frozen encoders, projector and
  selector are cast to the dtype (`cast_frozen`), so their weights live in it once and nothing is
  cast per call; the LM autocasts its prefill (`softnav.policy.softnav_agent` says why);
* SFT: accelerate's mixed precision (autocast; the trainable projector, LoRA and selector keep
  fp32 master weights and optimizer state), `mixed_precision` below;
* the paper preset's 3B LM is built or loaded directly in `lm.dtype` (no fp32 copy first);
* stored data (decision lists, the encoder's training, SFT samples) stays fp32: it is keyed by
  digests that do not depend on the machine.

docs/deviations.md §10 says what bf16 changes.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # torch is imported where a dtype is needed: loading a config stays torch-free
    import torch
    from torch import nn

PRECISIONS = ("auto", "fp32", "bf16")
CPU_BF16_FLAGS = ("amx_bf16", "avx512_bf16")
_said: set[str] = set()


class PrecisionError(ValueError):
    """`runtime.precision` names no known precision."""


@dataclass
class RuntimeConfig:
    """How the neural parts run (see the module docstring)."""

    precision: str = "auto"  # "auto" | "fp32" | "bf16"


def _cpuinfo_field(keys: tuple[str, ...], path: str | Path) -> str | None:
    """The first value of any of `keys` in /proc/cpuinfo (None where there is none, e.g. macOS)."""
    try:
        text = Path(path).read_text()
    except OSError:
        return None
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in keys:
            return value
    return None


def cpu_flags(path: str | Path = "/proc/cpuinfo") -> set[str]:
    """The CPU's feature flags from /proc/cpuinfo (empty where there is none, e.g. macOS)."""
    return set((_cpuinfo_field(("flags", "Features"), path) or "").split())


def cpu_model(path: str | Path = "/proc/cpuinfo") -> str:
    """The CPU's model name from /proc/cpuinfo, or the platform's processor string."""
    import platform

    model = _cpuinfo_field(("model name",), path)
    return model.strip() if model else platform.processor() or platform.machine()


def bf16_support(device: torch.device | str, flags: set[str] | None = None) -> tuple[bool, str]:
    """Whether `device` runs bf16 matrix products natively, and why (for the one-line message)."""
    import torch

    dev = torch.device(device)
    if dev.type == "cuda":
        return True, "CUDA device"
    if dev.type != "cpu":
        return False, f"{dev.type} device"
    have = sorted(set(CPU_BF16_FLAGS) & (cpu_flags() if flags is None else flags))
    if have:
        return True, f"the CPU reports {' and '.join(have)}"
    return False, f"the CPU reports neither {' nor '.join(CPU_BF16_FLAGS)}"


def resolve_precision(cfg: RuntimeConfig, device: torch.device | str = "cpu", *, quiet: bool = False) -> torch.dtype:
    """The compute dtype for `device`: fp32 or bf16 as set, or by `bf16_support` for ``auto``."""
    import torch

    dtypes = {"fp32": torch.float32, "bf16": torch.bfloat16}
    choice = cfg.precision
    if choice not in PRECISIONS:
        raise PrecisionError(f"runtime.precision {choice!r}: expected one of {', '.join(PRECISIONS)}")
    if choice == "fp32":
        return dtypes[choice]
    supported, why = bf16_support(device)
    if choice == "bf16":
        if not supported:  # honoured, since it was asked for, but said: it is many times slower
            _say(f"runtime.precision=bf16 on {torch.device(device).type}: {why}, so bf16 matrix products are "
                 "emulated, many times slower than fp32 (docs/results-training-speed.md); auto would pick fp32",
                 quiet)  # fmt: skip
        return dtypes[choice]
    chosen = "bf16" if supported else "fp32"
    _say(f"runtime.precision=auto: {chosen} on {torch.device(device).type} ({why})", quiet)
    return dtypes[chosen]


def _say(message: str, quiet: bool) -> None:
    """Print `message` to stderr once per process (unless `quiet`)."""
    if not quiet and message not in _said:
        _said.add(message)
        print(f"softnav: {message}", file=sys.stderr)


def mixed_precision(dtype: torch.dtype) -> str:
    """accelerate's `mixed_precision` argument for a compute dtype."""
    import torch

    return "bf16" if dtype == torch.bfloat16 else "no"


def cast_frozen(dtype: torch.dtype, *modules: nn.Module | None) -> None:
    """Cast frozen inference modules' floating-point parameters to `dtype` in place.

    Buffers keep their dtype: rotary inverse frequencies (the LM's, DINOv3's) must stay fp32, or
    angles at position ~300 drift by tenths of a radian once the frequencies are rounded to bf16.
    """
    import torch

    with torch.no_grad():
        for module in modules:
            if module is None:
                continue
            for param in module.parameters():
                if param.is_floating_point() and param.dtype != dtype:
                    param.data = param.data.to(dtype)


@contextmanager
def torch_threads(threads: int) -> Iterator[None]:
    """Run the block with `threads` torch threads (0: leave them as they are), then restore them.

    Results of float reductions depend on how they are split over threads, so a training run that
    must be repeatable fixes the count rather than inheriting the machine's.
    """
    import torch

    before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)
