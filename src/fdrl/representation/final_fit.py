"""The final F_phi fit (ours, ``representation.final_dynamics_epochs``): eq 6-8 on the frozen exported encoder.

After the last round a federated client exports the global encoder E_theta^(R) (eq 14 with the final
aggregate) beside its local F_phi, which trained against the client's own pre-aggregation encoder: the pair
never met, and the z(s, a) the agents' critics read would predict the next latent of another encoder. Before
export each client therefore fits F_phi to the encoder it is exported with: theta fixed (z(s), z(s') computed
once, no gradient), ``epochs`` passes of L_SA (eq 8 = w_dyn eq 6 + w_wa eq 7) over its training split in
minibatches of ``representation.batch_size``, wrong actions a derangement within each minibatch, a fresh Adam
at ``representation.learning_rate``, F_phi warm-started from its local state. 0 epochs exports the pair as
trained (the paper's procedure).
"""

from __future__ import annotations

import numpy as np
import torch

from fdrl.config import RepresentationSection
from fdrl.data import Transitions, permutation_batches
from fdrl.errors import check_finite
from fdrl.representation.dynamics import state_action_losses
from fdrl.representation.local_training import derangement
from fdrl.representation.networks import DynamicsModule, StateEncoder


def fit_dynamics(encoder: StateEncoder, dynamics: DynamicsModule, train: Transitions, cfg: RepresentationSection,
                 epochs: int, rng: np.random.Generator) -> list[float]:
    """Fit ``dynamics`` in place to the frozen ``encoder`` on ``train`` (eq 6-8 only); mean L_SA per epoch.

    ``encoder`` is not modified (no gradient reaches it: its outputs are computed once under ``no_grad``).
    """
    if epochs <= 0:
        return []
    device = next(encoder.parameters()).device

    def tensor(x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float32, device=device)

    with torch.no_grad():
        z, z_next = encoder(tensor(train.observations)), encoder(tensor(train.next_observations))
    actions = tensor(train.actions)
    optimiser = torch.optim.Adam(dynamics.parameters(), lr=cfg.learning_rate)
    history = []
    for epoch in range(epochs):
        total, steps = 0.0, 0
        for rows in permutation_batches(len(train), cfg.batch_size, rng):
            index = torch.as_tensor(rows, device=device)
            a = actions[index]
            wrong = a[torch.as_tensor(derangement(len(rows), rng), device=device)]
            z_rows = z[index]
            z_pred, z_pred_wrong = dynamics(z_rows, a), dynamics(z_rows, wrong)
            loss = state_action_losses(z_rows, z_pred, z_pred_wrong, z_next[index], cfg)["state_action_total"]
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            total, steps = total + loss.item(), steps + 1
        history.append(total / steps)
        check_finite(history[-1], what="final F_phi fit loss state_action_total", where=f"epoch {epoch}", epoch=epoch)
    return history
