"""One client's local training with plain ``nn.Module``s and ``torch.optim.Adam``, one step at a time.

The readable reference for ``ClientStack`` (tests check that a stack of one follows it to float
rounding) and the naive per-client baseline of ``benchmarks/representation_throughput.py``.
"""

from __future__ import annotations

import numpy as np
import torch

from fdrl.config import RepresentationSection
from fdrl.data import Transitions
from fdrl.representation.dynamics import state_action_losses
from fdrl.representation.local_training import LOSS_TERMS, EpochPlan
from fdrl.representation.networks import DynamicsModule, StateEncoder
from fdrl.representation.priors import state_losses


def make_optimizer(encoder: StateEncoder, dynamics: DynamicsModule, cfg: RepresentationSection) -> torch.optim.Adam:
    """Adam over E_theta and F_phi with the paper's learning rate (section 4.1)."""
    return torch.optim.Adam([*encoder.parameters(), *dynamics.parameters()], lr=cfg.learning_rate)


def module_losses(encoder: StateEncoder, dynamics: DynamicsModule, data: Transitions, first: np.ndarray,
                  second: np.ndarray, wrong: np.ndarray, cfg: RepresentationSection) -> dict[str, torch.Tensor]:
    """Every loss term of one step on rows ``first`` (t1) and ``second`` (t2); a~ = a_t1[wrong]."""
    def rows(x: np.ndarray, index: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(x[index], dtype=torch.float32)

    z1, z1_next = encoder(rows(data.observations, first)), encoder(rows(data.next_observations, first))
    z2, z2_next = encoder(rows(data.observations, second)), encoder(rows(data.next_observations, second))
    a1, a2 = rows(data.actions, first), rows(data.actions, second)
    losses = state_losses(z1, z1_next, z2, z2_next, a1, a2, rows(data.rewards, first), rows(data.rewards, second),
                          cfg)
    z_s, z_target = z1.detach(), z1_next.detach()  # stop-gradient of section 3.4.1
    return losses | state_action_losses(z_s, dynamics(z_s, a1), dynamics(z_s, a1[wrong]), z_target, cfg)


def train_modules_epoch(encoder: StateEncoder, dynamics: DynamicsModule, optimizer: torch.optim.Optimizer,
                        data: Transitions, plan: EpochPlan, cfg: RepresentationSection) -> dict[str, float]:
    """One epoch of ``plan``: per step, L_state + L_SA backward and one Adam step; the mean of each term."""
    sums = dict.fromkeys(LOSS_TERMS, 0.0)
    for first, second, wrong in zip(plan.first, plan.second, plan.wrong, strict=True):
        losses = module_losses(encoder, dynamics, data, first, second, wrong, cfg)
        optimizer.zero_grad(set_to_none=True)
        (losses["state_total"] + losses["state_action_total"]).backward()
        optimizer.step()
        for k in LOSS_TERMS:
            sums[k] += float(losses[k].detach())
    return {k: v / len(plan.first) for k, v in sums.items()}
