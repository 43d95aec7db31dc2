"""Test hook for the Ray executor: a stage whose worker process dies once, right after its first checkpoint.

``DiesOnce(stage, kind, markers)`` wraps a local stage function (``fdrl.pipeline.pretrain_stage`` /
``train_stage``). In the Ray worker it logs each attempt (``fresh`` or ``resumed``: whether the stage's checkpoint
existed when the attempt began) to ``markers/attempts.log``; the first attempt ``os._exit``s at the first progress
call after the checkpoint appears, as a worker killed mid-run would, leaving ``markers/<kind>-<method>.died``.
``LogsWhere`` records where a stage ran (a ``run.storage`` task: its scratch directory, not the run directory).
Only tests use them: the test registers this module to be pickled by value (Ray workers cannot import ``tests``).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from fdrl.layout import RunLayout


def checkpoint_of(layout: RunLayout, kind: str, method: str) -> Path:
    """The file a stage resumes from: the train stage's batch checkpoint, pretraining seed 0's round state."""
    if kind == "train":
        return layout.root / "rl" / method / "checkpoint.safetensors"
    return layout.pretraining(method, 0) / "state.npz"


class _ExitAfterCheckpoint:
    """A Progress that ends the process at its first call once ``checkpoint`` exists (once: ``marker``)."""

    def __init__(self, progress, checkpoint: Path, marker: Path) -> None:
        self.progress, self.checkpoint, self.marker = progress, checkpoint, marker

    def _maybe_die(self) -> None:
        if self.checkpoint.is_file() and not self.marker.exists():
            self.marker.touch()
            os._exit(1)

    def start(self, name: str, total: int | None) -> None:
        self.progress.start(name, total)

    def advance(self, name: str, n: int = 1) -> None:
        self._maybe_die()
        self.progress.advance(name, n)

    def info(self, message: str) -> None:
        self.progress.info(message)


@dataclass
class DiesOnce:
    """A stage function whose first attempt per method dies after its first checkpoint."""

    stage: Callable
    kind: str
    markers: Path

    def __call__(self, config, layout: RunLayout, method: str, progress) -> bool:
        checkpoint = checkpoint_of(layout, self.kind, method)
        with open(self.markers / "attempts.log", "a") as log:
            log.write(f"{self.kind}/{method} {'resumed' if checkpoint.is_file() else 'fresh'}\n")
        marker = self.markers / f"{self.kind}-{method}.died"
        return self.stage(config, layout, method, _ExitAfterCheckpoint(progress, checkpoint, marker))


@dataclass
class LogsWhere:
    """A stage function that, once its stage returns, logs to ``markers/where.log`` the directory it ran in and how
    many of its own output files (``fdrl.storage.stage_outputs``) the run directory ``run_dir`` held then."""

    stage: Callable
    kind: str
    markers: Path
    run_dir: Path

    def __call__(self, config, layout: RunLayout, method: str, progress) -> bool:
        from fdrl.storage import local_files, stage_outputs

        did = self.stage(config, layout, method, progress)
        held = len(local_files(self.run_dir, stage_outputs(self.kind, method)))
        with open(self.markers / "where.log", "a") as log:
            log.write(f"{self.kind}/{method} {layout.root} {held}\n")
        return did
