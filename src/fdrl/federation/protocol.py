"""What a client sends the server each round, and the conventions both engines share.

A reply carries the client's shared parameters after local training (the state encoder theta_i,
plus F_phi when ``federation.share_dynamics``), its summary e_i (the Gram fingerprint of section
3.4.2), its per-epoch losses, its number of training examples and its held-out F_phi diagnostics.
Raw data, replay buffers and policies never leave a client. Seeds are derived from (pretraining seed,
client id, round) so that the embedded runner and Flower train every client identically. A client
whose loss became NaN or inf sends no arrays: both engines stop the run with ``divergence_error``
(one line, for resume).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from fdrl.errors import TrainingError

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
    diagnostics: dict[str, float] = field(default_factory=dict)
    """Held-out F_phi diagnostics after local training (``local_training.validation_diagnostics``)."""


@dataclass(frozen=True)
class Member:
    """One client of one pretraining seed: the unit a ``ClientStack`` row trains (``fdrl.federation.seeds``)."""

    seed: int
    client: str

    @property
    def key(self) -> str:
        return f"seed{self.seed}/{self.client}"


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


def round_seed(seed: int, client: str, round_number: int) -> int:
    """The seed of ``client``'s local training and summary in round ``round_number`` (1-based).

    ``seed`` is the pretraining seed (``seeds.pretraining_seed``: the run seed for pretraining seed 0).
    """
    return derive_seed(seed, "round", round_number, client)


def init_seed(seed: int) -> int:
    """The seed of theta^0 of pretraining seed ``seed``: its clients start from the same networks (Algorithm 1)."""
    return derive_seed(seed, "init")


def final_fit_seed(seed: int, client: str) -> int:
    """The seed of ``client``'s final F_phi fit (minibatch order, wrong actions) and its diagnostics."""
    return derive_seed(seed, "final-fit", client)


def divergence_error(method: str, client: str, round_number: int, what: str, value: float, epoch: int,
                     seed: int = 0) -> TrainingError:
    """The one-line error that stops pretraining when ``client``'s loss became NaN or inf (both engines).

    A non-finite loss is a numerical failure of the run's hyperparameters, not a faulty client, so the
    run stops (instead of excluding the client) and the last completed round's state is kept for resume.
    ``seed`` is the pretraining seed the client belongs to.
    """
    at = f"client {client}, pretraining seed {seed}, round {round_number}" + (f", epoch {epoch}" if epoch >= 0 else "")
    kept = (f"pretrain/{method}/seed{seed}/state.npz keeps round {round_number - 1}" if round_number > 1
            else "no round had completed, nothing was saved")
    return TrainingError(f"{what} became {value} in stage 'pretrain' (method {method}, {at}); {kept}. Lower "
                         f"representation.learning_rate in the run directory's config.toml (or check {client}'s "
                         f"data), then rerun `fdrl pretrain --method {method} --out RUN_DIR` to resume (should it "
                         f"diverge again at once, the saved state is itself too far gone: delete "
                         f"RUN_DIR/pretrain/{method})")
