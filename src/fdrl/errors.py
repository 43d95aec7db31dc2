"""Errors that the CLI turns into one clear line (no traceback unless ``--debug``).

Every error a user can cause (bad config, unknown task, corrupt file, NaN loss) is an
``FdrlError`` whose message names the problem, the file or key, and the fix.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class FdrlError(Exception):
    """Base class: a user-facing error with a one-line message."""


class ConfigError(FdrlError):
    """An unknown, mistyped or out-of-range configuration value."""


class DataError(FdrlError):
    """A missing, truncated, corrupt or mismatched dataset or checkpoint."""


class TrainingError(FdrlError):
    """A training run that cannot go on (e.g. a NaN or inf loss)."""


class FederationError(FdrlError):
    """A federated round that cannot complete (e.g. no client replied)."""


class NonFiniteError(TrainingError):
    """A NaN or inf loss; ``what``, ``value``, ``where`` and ``epoch`` (the local epoch, -1 when none applies)
    let a caller name more context (client, round)."""

    def __init__(self, message: str, what: str = "", value: float = float("nan"), where: str = "",
                 epoch: int = -1) -> None:
        super().__init__(message)
        self.what, self.value, self.where, self.epoch = what, value, where, epoch

    def __reduce__(self):  # picklable across worker processes with its fields
        return type(self), (str(self), self.what, self.value, self.where, self.epoch)


def did_you_mean(word: str, options: Iterable[object], cutoff: float = 0.6) -> str:
    """`` (did you mean X?)`` for the option nearest to ``word`` (``difflib``), or "" when none is near."""
    nearest = difflib.get_close_matches(word, [str(o) for o in options], n=1, cutoff=cutoff)
    return f" (did you mean {nearest[0]}?)" if nearest else ""


def check_finite(value: float, *, what: str, where: str, epoch: int = -1) -> float:
    """Raise ``NonFiniteError`` (a ``TrainingError``) naming ``what`` and ``where`` if ``value`` is NaN or inf;
    ``epoch`` (if the check is inside an epoch loop) is kept as the error's field."""
    if value != value or value in (float("inf"), float("-inf")):
        raise NonFiniteError(
            f"{what} became {value} at {where}; the last good checkpoint is kept. Lower the learning rate in "
            "the run directory's config.toml (or check the data), then resume with `fdrl <stage> --out RUN_DIR`.",
            what, value, where, epoch)
    return value
