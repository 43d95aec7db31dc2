"""An optional Weights & Biases mirror of the TensorBoard scalars (``--track``, as CleanRL offers).

The mirror logs explicitly rather than through ``wandb.init(sync_tensorboard=True)``: every
``fdrl.live.log_scalars(directory, step, scalars)`` call becomes one ``run.log`` whose keys are prefixed with
the TensorBoard directory relative to ``RUN_DIR/tensorboard`` (``rl/fdrl/reach-v3/seed0/success``), and each
prefix gets its own step metric ``<prefix>/step`` (``define_metric``). Pretraining rounds and the RL steps
of many agents sit on different, restarting step axes, and wandb drops a ``log(step=)`` that goes back; the
event files are not re-read, so nothing depends on a watcher thread catching up before the run ends.
The run's config holds the resolved fdrl config (the TensorBoard ``hyperparameters`` text, as a dict).

``mode="offline"`` (or ``WANDB_MODE=offline``) writes the run under ``WANDB_DIR`` (default: the run directory)
without a network; ``wandb sync`` uploads it later.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from fdrl.config import Config, to_dict
from fdrl.errors import ConfigError
from fdrl.layout import RunLayout
from fdrl.live import add_mirror, remove_mirror

INSTALL_HINT = "pip install 'fdrl[track]'"


@dataclass(frozen=True)
class TrackOptions:
    """Where the run goes: W&B project and entity (None: the account's default), run name, and mode
    (``online``/``offline``; None: ``WANDB_MODE`` or wandb's default)."""

    project: str = "fdrl"
    entity: str | None = None
    name: str | None = None
    mode: str | None = None


def require_wandb():
    """The ``wandb`` module, or a ``ConfigError`` naming the install command (before anything is written)."""
    try:
        import wandb
    except ImportError:
        raise ConfigError(f"--track needs Weights & Biases, which is not installed; run `{INSTALL_HINT}` "
                          "(or drop --track)") from None
    return wandb


class WandbMirror:
    """A ``fdrl.live`` mirror: one ``run.log`` per ``log_scalars`` call, keyed ``<prefix>/<tag>``."""

    def __init__(self, run, root: Path) -> None:
        self.run, self.root = run, Path(root)
        self.prefixes: set[str] = set()

    def prefix(self, directory: Path) -> str:
        directory = Path(directory)
        return (directory.relative_to(self.root) if directory.is_relative_to(self.root) else directory.name).as_posix()

    def __call__(self, directory: Path, step: int, scalars: dict[str, float]) -> None:
        prefix = self.prefix(directory)
        if prefix not in self.prefixes:
            self.run.define_metric(f"{prefix}/step", hidden=True)
            self.run.define_metric(f"{prefix}/*", step_metric=f"{prefix}/step")
            self.prefixes.add(prefix)
        self.run.log({f"{prefix}/{tag}": value for tag, value in scalars.items()} | {f"{prefix}/step": step})


@contextmanager
def tracked(config: Config, layout: RunLayout, options: TrackOptions) -> Iterator[object]:
    """Open a W&B run for the block, mirror every TensorBoard scalar to it, and finish it (exit code 1 if the
    block raised). Yields the run (its ``name``, ``dir`` and ``settings.mode`` for the CLI to print)."""
    wandb = require_wandb()
    directory = Path(os.environ.get("WANDB_DIR") or layout.root)
    directory.mkdir(parents=True, exist_ok=True)  # (wandb warns on a missing one)
    run = wandb.init(project=options.project, entity=options.entity, name=options.name, mode=options.mode,
                     dir=str(directory), config=to_dict(config), settings=wandb.Settings(silent=True, console="off"))
    mirror = WandbMirror(run, layout.tensorboard)
    add_mirror(mirror)
    exit_code = 1
    try:
        yield run
        exit_code = 0
    finally:
        remove_mirror(mirror)
        run.finish(exit_code=exit_code)
