"""The seed each pretraining seed draws from (which pretraining seeds a run has, and which one serves each RL seed,
is the run layout's: ``fdrl.layout.pretrain_seeds`` and ``encoder_seed``).

Pretraining seed k of run seed s draws everything from ``s + k``.
"""

from __future__ import annotations


def pretraining_seed(run_seed: int, seed_index: int) -> int:
    """The seed that pretraining seed ``seed_index`` derives its init, minibatch and wrong-action seeds from."""
    return int(run_seed) + int(seed_index)
