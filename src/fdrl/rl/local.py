"""The ``local`` end-to-end baseline (section 4.2, item 3): E_theta and F_phi trained with the policy, no federation.

Each agent's encoder and dynamics module have the pretrained methods' architecture but start from a fresh
initialisation and see only the agent's own replay data. Who gets which gradient, per update:

- E_theta: the robotics priors and variance term (eq 1-5) on the replay minibatch, and the critics' TD loss
  through z(s) and through z(s, a) = F_phi(z(s), a) in the critic input.
- F_phi: eq 6-8 with z(s) and z(s') detached (the paper's stop-gradient), and the critics' TD loss.
- actor: the actor loss only, with z(s) detached; its gradient reaches the action through F_phi, but F_phi's
  parameters are not stepped by the actor loss (they belong to the critic optimiser, which clears them).
- the TD target's z(s') and z(s', a~) use the current E_theta and F_phi without gradient (no target encoder).

Pairs (t1, t2) for eq 2-4 and the wrong actions of eq 7 pair row i of the minibatch with row i+1 (rows are
drawn independently, so this is a within-batch permutation that needs no extra randomness).
"""

from __future__ import annotations

import torch

from fdrl.config import RepresentationSection
from fdrl.representation.dynamics import state_action_losses
from fdrl.representation.priors import state_losses
from fdrl.rl.buffer import Batch
from fdrl.rl.embeddings import StackedRepresentation


def representation_loss(representation: StackedRepresentation, cfg: RepresentationSection):
    """The auxiliary loss ``(batch, z(s), z(s')) -> [K]``: L_state (eq 5) + L_SA (eq 8) of every agent."""

    def loss(batch: Batch, z: torch.Tensor, z_next: torch.Tensor) -> torch.Tensor:
        a, r = batch.actions, batch.rewards

        def pair(x: torch.Tensor) -> torch.Tensor:
            return torch.roll(x, shifts=1, dims=1)

        state = state_losses(z, z_next, pair(z), pair(z_next), a, pair(a), r, pair(r), cfg)["state_total"]
        z_fixed, z_next_fixed = z.detach(), z_next.detach()
        z_pred = representation.z_sa(z_fixed, a)
        z_pred_wrong = representation.z_sa(z_fixed, pair(a))
        dynamics = state_action_losses(z_pred, z_pred_wrong, z_next_fixed, cfg)["state_action_total"]
        return state + dynamics

    return loss
