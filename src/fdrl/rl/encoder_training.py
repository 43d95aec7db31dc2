"""Encoders that train beside TD3 on their own loss only, read by the networks through fixed copies: TD7's
decoupled design (Fujimoto et al., NeurIPS 2023, sfujim/TD7, TD7.py), shared by ``sale`` and by
``rl.encoder_training = decoupled`` (issue 28 item 3c).

``DecoupledEncoders`` is the mechanism, written once: the trained encoders, their Adam, and two fixed copies that
actor and critics read, ``fixed`` for s and the older ``fixed_target`` for s' in the TD target; after every
``rl.encoder_refresh_every``-th update fixed_target <- fixed <- the trained encoders (TD7's
``target_update_rate``), so the networks' inputs are stationary between refreshes. The fixed copies have no
gradient, so no actor or critic gradient can reach the trained encoders.

``ReplayRepresentation`` is ``rl.encoder_training = decoupled`` for the pretrained methods (fdrl, fedavg,
centralized): the exported ``StackedRepresentation`` (E_theta, F_phi) is the initialisation, and every TD3 update
first takes one Adam step of it (``representation.learning_rate``, pretraining's optimiser settings) on eq 1-8,
the losses pretraining used (``StackedRepresentation.losses`` through ``fdrl.rl.local.representation_loss``),
on a ``LossBatch`` of replay rows: the update's TD minibatch as the (s_t1, a_t1, r_t1, s'_t1) rows (TD7's encoder
step uses the same minibatch), a second batch for the pairs of eq 2-4 drawn as pretraining draws it
(``representation.pair_sampling``: independent = other replay rows; permutation = the first batch under a
derangement) and the wrong actions of eq 7 (or InfoNCE's K) from a derangement of the first batch
(``replay_representation_batch``). Against Algorithm 2, where the encoders stay frozen (``frozen``).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from fdrl.config import RepresentationSection
from fdrl.representation.local_training import derangement
from fdrl.representation.model import StackedRepresentation
from fdrl.rl.buffer import Batch, StackedReplayBuffer
from fdrl.rl.local import RepresentationBatch, representation_loss
from fdrl.rl.optim import make_adam


def refreshes_after(update: int, every: int) -> bool:
    """Whether the fixed copies are refreshed after update number ``update`` (counted from 1): every ``every``-th."""
    return update % every == 0


class DecoupledEncoders:
    """Trained ``encoders`` (a module with ``z`` and ``z_sa``), their Adam at ``learning_rate`` and the two fixed
    copies TD3 reads; ``prefix`` names their tensors in checkpoints (``<prefix>_encoders``, ``<prefix>_fixed``,
    ``<prefix>_fixed_target``, ``<prefix>_optimizer``)."""

    def __init__(self, encoders: nn.Module, every: int, learning_rate: float, prefix: str,
                 graphed: bool = False) -> None:
        self.every, self.prefix = every, prefix
        self.encoders = encoders
        self.fixed = copy.deepcopy(encoders).requires_grad_(False)
        self.fixed_target = copy.deepcopy(encoders).requires_grad_(False)
        self.params = [p for p in encoders.parameters() if p.requires_grad]
        self.optimizer = make_adam(self.params, learning_rate, graphed)

    def take_step(self, loss: torch.Tensor) -> None:
        """One Adam step of the trained encoders on the per-agent ``loss [K]`` (summed: agent k's gradient is its own;
        gradients for the encoders only)."""
        self.optimizer.zero_grad()
        loss.sum().backward(inputs=self.params)
        self.optimizer.step()

    def refreshes_after(self, update: int) -> bool:
        """Whether update number ``update`` (from 1) ends with a refresh of the fixed copies."""
        return refreshes_after(update, self.every)

    @torch.no_grad()
    def maybe_refresh(self, update: int) -> None:
        """After update ``update``: fixed_target <- fixed <- encoders when ``refreshes_after(update)`` (every tensor,
        in place, so a recorded graph keeps reading them)."""
        if self.refreshes_after(update):
            for target, fixed, current in zip(self.fixed_target.parameters(), self.fixed.parameters(),
                                              self.encoders.parameters(), strict=True):
                target.copy_(fixed)
                fixed.copy_(current)

    def networks(self) -> dict[str, nn.Module]:
        """The three modules by checkpoint prefix."""
        return {f"{self.prefix}_encoders": self.encoders, f"{self.prefix}_fixed": self.fixed,
                f"{self.prefix}_fixed_target": self.fixed_target}

    def optimizers(self) -> dict[str, torch.optim.Adam]:
        return {f"{self.prefix}_optimizer": self.optimizer}


class ReplayRepresentation(DecoupledEncoders):
    """``rl.encoder_training = decoupled``: pretrained ``representation`` (modified: E_theta and F_phi trainable)
    trained on replay rows with eq 1-8 of ``cfg`` (the representation section), read by TD3 through fixed copies
    refreshed every ``every`` updates.

    With ``cfg.dynamics_target = ema`` eq 6-8's target z(s') comes from an EMA target encoder, which the encoder
    files do not hold: it starts as a copy of the loaded E_theta (as pretraining's starts as a copy of theta^0).
    """

    def __init__(self, representation: StackedRepresentation, cfg: RepresentationSection, every: int) -> None:
        representation.encoder.requires_grad_(True)
        representation.dynamics.requires_grad_(True)
        if cfg.dynamics_target == "ema" and representation.target_encoder is None:
            representation.target_encoder = copy.deepcopy(representation.encoder).requires_grad_(False)
        super().__init__(representation, every, cfg.learning_rate, "decoupled")
        self.cfg = cfg

    def step(self, batch: RepresentationBatch) -> dict[str, torch.Tensor]:
        """One Adam step on eq 1-8 (L_state + L_SA) of ``batch``; every loss term per agent ``[K]`` (detached), as
        ``representation_<term>`` and their sum ``representation_loss``."""
        total, terms = representation_loss(self.encoders, self.cfg, batch, fused=True)
        self.take_step(total)
        return terms


def replay_representation_batch(buffer: StackedReplayBuffer, first: Batch, rngs: Sequence[np.random.Generator],
                                pair_sampling: str) -> RepresentationBatch:
    """The replay rows of one encoder step of every agent: the TD minibatch ``first`` [K, B] as the t1 rows; the t2
    rows of eq 2-4 (``pair_sampling``: independent = B rows drawn uniformly from agent k's filled replay, with
    replacement as its minibatch; permutation = ``first`` under a derangement); the wrong-action positions (eq 7) a
    derangement of the first batch. Agent k draws from its own generator ``rngs[k]``, second batch then wrong
    actions (pretraining's order), after its minibatch and noise."""
    K, B = first.actions.shape[:2]
    seconds, wrongs = [], []
    for rng in rngs:
        seconds.append(rng.integers(0, buffer.size, B) if pair_sampling == "independent" else derangement(B, rng))
        wrongs.append(derangement(B, rng))
    device = first.actions.device
    rows = np.stack(seconds)
    if pair_sampling == "independent":
        second = buffer.sample(rows)
    else:
        positions = torch.as_tensor(rows, device=device)
        agents = torch.arange(K, device=device)[:, None]
        second = Batch(*(field[agents, positions] for field in first))
    return RepresentationBatch(first, second, torch.as_tensor(np.stack(wrongs), device=device))
