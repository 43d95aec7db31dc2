"""Live view: TensorBoard event files in ``RUN_DIR/tensorboard/<stage>/<name>`` while a run goes.

``tensorboard --logdir RUN_DIR`` then shows pretraining losses per client and round, aggregation
weights, and RL success and return per agent. Writers are cached per directory; ``close_all`` flushes.
"""

from __future__ import annotations

from pathlib import Path

_writers: dict[Path, object] = {}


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


def close_all() -> None:
    for w in _writers.values():
        w.close()
    _writers.clear()
