"""What every benchmark script ends with: one JSON line on stdout, and in `--out FILE` if given.

Each line says which machine made it (`machine`): the figures of one CPU do not carry over to
another (bf16 is several times faster than fp32 where the CPU has AMX and many times slower where
it is emulated), so a figure is only compared with figures of the same machine.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from softnav.runtime import CPU_BF16_FLAGS, cpu_flags, cpu_model


def machine() -> dict[str, Any]:
    """The CPU that ran a benchmark: model, cores, and the vector and bf16 features that set its speed."""
    flags = cpu_flags()
    return {
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "bf16_flags": sorted(set(CPU_BF16_FLAGS) & flags),
        "avx512f": "avx512f" in flags,
        "avx2": "avx2" in flags,
    }


def emit(result: dict[str, Any], out: Path | None) -> None:
    result = {**result, "machine": result.get("machine", machine())}
    line = json.dumps(result)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(line + "\n")
    print(line)
