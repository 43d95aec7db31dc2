"""What a client sends the server each round, and the conventions both engines share.

A reply carries the client's shared parameters after local training (the state encoder theta_i,
plus F_phi when ``federation.share_dynamics``), its summary e_i (the Gram fingerprint of section
3.4.2), its per-epoch losses and its number of training examples. Raw data, replay buffers and
policies never leave a client. Seeds are derived from (run seed, client id, round) so that the
embedded runner and Flower train every client identically. A client whose loss became NaN or inf
sends no arrays: both engines stop the run with ``divergence_error`` (one line, for resume).
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from fdrl.errors import NonFiniteError, TrainingError

POOLED_CLIENT = "pooled"
"""Client id of the centralized baseline: one client holding the pooled data of every task."""

ENCODER_PREFIX = "encoder."
DYNAMICS_PREFIX = "dynamics."
LOCAL_BUFFERS = ("obs_mean", "obs_std")
"""Per-client input standardisation buffers: never averaged across clients."""


@dataclass
class ClientReply:
    """One client's answer to a training round."""

    client: str
    arrays: dict[str, np.ndarray]
    summary: np.ndarray
    losses: list[dict[str, float]] = field(default_factory=list)
    num_examples: int = 0


def shared_names(names: Iterable[str], share_dynamics: bool) -> list[str]:
    """The parameter names a client sends: theta (``encoder.*``), and F_phi (``dynamics.*``) if shared."""
    prefixes = (ENCODER_PREFIX, DYNAMICS_PREFIX) if share_dynamics else (ENCODER_PREFIX,)
    return [n for n in names if n.startswith(prefixes) and n.rsplit(".", 1)[-1] not in LOCAL_BUFFERS]


def derive_seed(run_seed: int, *parts: int | str) -> int:
    """A 32-bit seed from the run seed and any mix of ints and strings (stable across engines)."""
    entropy: list[int] = [int(run_seed)]
    for part in parts:
        entropy += list(part.encode()) if isinstance(part, str) else [int(part)]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


def round_seed(run_seed: int, client: str, round_number: int) -> int:
    """The seed of ``client``'s local training and summary in round ``round_number`` (1-based)."""
    return derive_seed(run_seed, "round", round_number, client)


def init_seed(run_seed: int) -> int:
    """The seed of theta^0: every client starts from the same initial networks (Algorithm 1)."""
    return derive_seed(run_seed, "init")


def failed_epoch(exc: NonFiniteError) -> int:
    """The local epoch in which a stack of one client hit a non-finite loss (-1 if not named)."""
    match = re.search(r"epoch (\d+)", exc.where)
    return int(match.group(1)) if match else -1


def divergence_error(method: str, client: str, round_number: int, what: str, value: float, epoch: int) -> TrainingError:
    """The one-line error that stops pretraining when ``client``'s loss became NaN or inf (both engines).

    A non-finite loss is a numerical failure of the run's hyperparameters, not a faulty client, so the
    run stops (instead of excluding the client) and the last completed round's state is kept for resume.
    """
    at = f"client {client}, round {round_number}" + (f", epoch {epoch}" if epoch >= 0 else "")
    kept = (f"pretrain/{method}/state.npz keeps round {round_number - 1}" if round_number > 1
            else "no round had completed, nothing was saved")
    return TrainingError(f"{what} became {value} in stage 'pretrain' (method {method}, {at}); {kept}. Lower "
                         f"representation.learning_rate in the run directory's config.toml (or check {client}'s "
                         f"data), then rerun `fdrl pretrain --method {method} --out RUN_DIR` to resume")
