"""The torch device of a run: one function that every stage and the CLI use.

``run.device`` is ``auto`` (cuda when torch sees a GPU, else cpu), ``cpu`` or ``cuda``. The CLI
checks it before any stage runs, so ``cuda`` on a machine without a GPU stops with one line before
anything is collected or written.
"""

from __future__ import annotations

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
