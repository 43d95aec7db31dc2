"""Live view: TensorBoard event files in ``RUN_DIR/tensorboard/<stage>/<name>`` while a run goes.

``tensorboard --logdir RUN_DIR`` then shows pretraining losses and held-out diagnostics per client and
round, aggregation weights, and per RL agent its success and return, the mean of every loss term over each
evaluation window, environment steps per second and the run's hyperparameters (the resolved config, as text).
Writers are cached per directory; ``close_all`` flushes. A mirror (``add_mirror``, e.g. ``fdrl.tracking``'s
Weights & Biases run) receives every ``log_scalars`` call as well, a parallel method's worker's included.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

from fdrl.config import Config, to_toml

_writers: dict[Path, object] = {}
Mirror = Callable[[Path, int, dict[str, float]], None]
_mirrors: list[Mirror] = []


def writer(directory: Path):
    """A cached ``SummaryWriter`` for ``directory`` (created on first use)."""
    from torch.utils.tensorboard import SummaryWriter

    directory = Path(directory)
    if directory not in _writers:
        _writers[directory] = SummaryWriter(log_dir=str(directory))
    return _writers[directory]


def log_scalars(directory: Path, step: int, scalars: dict[str, float]) -> None:
    """Write each ``tag -> value`` of ``scalars`` at ``step`` and flush (so a live viewer sees it)."""
    w = writer(directory)
    for tag, value in scalars.items():
        w.add_scalar(tag, float(value), global_step=int(step))
    w.flush()
    mirror_scalars(directory, step, scalars)


def mirror_scalars(directory: Path, step: int, scalars: dict[str, float]) -> None:
    """Send one ``log_scalars`` call to every mirror of this process (``fdrl.workers.Relay`` replays a worker's)."""
    for mirror in _mirrors:
        mirror(Path(directory), int(step), {tag: float(value) for tag, value in scalars.items()})


def mirrored() -> bool:
    """Whether this process has a mirror (so worker processes should relay their scalars to it)."""
    return bool(_mirrors)


def add_mirror(mirror: Mirror) -> None:
    """Send every later ``log_scalars(directory, step, scalars)`` to ``mirror`` too (until ``remove_mirror``)."""
    _mirrors.append(mirror)


def remove_mirror(mirror: Mirror) -> None:
    _mirrors.remove(mirror)


def log_text(directory: Path, tag: str, text: str) -> None:
    """Write ``text`` under ``tag`` (step 0), e.g. the run's resolved config as its hyperparameters."""
    w = writer(directory)
    w.add_text(tag, text, global_step=0)
    w.flush()


def log_hyperparameters(config: Config, directories: Iterable[Path]) -> None:
    """The run's resolved config (TOML) as the ``hyperparameters`` text of each TensorBoard directory."""
    text = "```toml\n" + to_toml(config) + "```"
    for directory in directories:
        log_text(directory, "hyperparameters", text)


class LossWindow:
    """Running sums of per-agent losses between two evaluations, for their means over the window.

    ``add`` takes one update's ``name -> [K]`` losses (the actor's only every ``policy_delay`` updates, so each
    name keeps its own count); ``means`` returns ``name -> [K]`` means and starts a new window.
    """

    def __init__(self) -> None:
        self.sums: dict[str, object] = {}
        self.counts: dict[str, int] = {}

    def add(self, losses: dict) -> None:
        for name, value in losses.items():
            value = value.detach()
            self.sums[name] = value.clone() if name not in self.sums else self.sums[name] + value
            self.counts[name] = self.counts.get(name, 0) + 1

    def means(self) -> dict:
        out = {name: total / self.counts[name] for name, total in self.sums.items()}
        self.sums, self.counts = {}, {}
        return out


def close_all() -> None:
    for w in _writers.values():
        w.close()
    _writers.clear()
