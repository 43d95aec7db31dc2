"""The torch device of a run: one function that every stage and the CLI use.

``run.device`` is ``auto`` (cuda when torch sees a GPU, else cpu), ``cpu`` or ``cuda``. The CLI
checks it before any stage runs, so ``cuda`` on a machine without a GPU stops with one line before
anything is collected or written. ``resolve_precision`` turns ``rl.precision`` into the dtype of a TD3 update on
that device (``auto``: bf16 only where a probe matmul shows it faster).
"""

from __future__ import annotations

import functools
import time
from typing import TYPE_CHECKING

from fdrl.errors import ConfigError

if TYPE_CHECKING:
    import torch


def resolve_device(name: str) -> torch.device:
    """``auto`` = cuda when available, else cpu; ``cuda`` without a GPU is a one-line ``ConfigError``."""
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("run.device = cuda but torch sees no CUDA GPU; use --device cpu or auto")
    if name not in ("cpu", "cuda"):
        raise ConfigError(f"run.device = {name!r} is not one of auto, cpu, cuda")
    return torch.device(name)


PROBE_SHAPE = (8, 256, 256)
"""The probe's operands: 8 batched 256 x 256 matmuls, a K = 4 critic layer of 2x256 networks at batch 256."""


@functools.cache
def bf16_speedup(device_type: str) -> float:
    """fp32 time / bf16 time of one probe matmul on ``device_type`` (best of 3 after a warm-up), measured once per
    process: above 1 where bf16 is faster. On a CPU without bf16 instructions bf16 is emulated and slower (a 2-core
    AMD EPYC without AVX-512: about 20x on a TD3 update, docs/experiments/rl-throughput.md)."""
    import torch

    device = torch.device(device_type)
    a = torch.randn(PROBE_SHAPE, generator=torch.Generator().manual_seed(0)).to(device)

    def best(x: torch.Tensor) -> float:
        times = []
        for _ in range(4):
            if device.type == "cuda":
                torch.cuda.synchronize()
            start = time.perf_counter()
            torch.bmm(x, x)
            if device.type == "cuda":
                torch.cuda.synchronize()
            times.append(time.perf_counter() - start)
        return min(times[1:])

    return best(a) / max(best(a.bfloat16()), 1e-9)


def resolve_precision(requested: str, device: torch.device) -> tuple[str, str | None]:
    """``rl.precision`` on ``device``: (fp32 or bf16, a one-line note for the run's log or None).

    ``auto`` is bf16 only where the probe (``bf16_speedup``) shows it faster; ``bf16`` where the probe shows it
    slower is kept, with a note saying by how much and what to set instead.
    """
    if requested == "fp32":
        return "fp32", None
    speedup = bf16_speedup(device.type)
    if requested == "auto":
        return ("bf16" if speedup > 1.0 else "fp32"), None
    if speedup < 1.0:
        return "bf16", (f"rl.precision = bf16 is {1.0 / speedup:.1f}x slower than fp32 on this {device.type} (a probe "
                        f"matmul; no native bf16); set rl.precision=fp32 or auto")
    return "bf16", None
