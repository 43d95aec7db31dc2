"""Which pretraining seeds a run has, and which one each RL seed's agents use.

With ``federation.pretrain_per_seed`` (the default) RL seed k of a pretrained method uses representations
pretrained with pretraining seed k, so a seed covers the whole pipeline (initialisation, minibatch order,
wrong-action permutations of the representation, then TD3); all seeds of a method pretrain as one batched
job. Without it one pretraining (seed 0) serves every RL seed: the cheaper reading of the paper.
Pretraining seed k of run seed s draws everything from ``s + k``; the offline datasets are the same files
for every seed (they come from the run seed alone).
"""

from __future__ import annotations

from fdrl.config import Config


def pretrain_seeds(config: Config) -> list[int]:
    """The pretraining seed indices of the run: one per RL seed, or just 0."""
    return list(range(config.rl.seeds)) if config.federation.pretrain_per_seed else [0]


def encoder_seed(config: Config, rl_seed_index: int) -> int:
    """The pretraining seed whose encoders RL seed ``rl_seed_index`` uses."""
    return rl_seed_index if config.federation.pretrain_per_seed else 0


def pretraining_seed(run_seed: int, seed_index: int) -> int:
    """The seed that pretraining seed ``seed_index`` derives its init, minibatch and wrong-action seeds from."""
    return int(run_seed) + int(seed_index)
