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
from fdrl.representation.dynamics import wrong_action_count
from fdrl.representation.local_training import cycle_powers, derangement
from fdrl.representation.model import StackedRepresentation


def fit_dynamics(rep: StackedRepresentation, train: Transitions, cfg: RepresentationSection, epochs: int,
                 rng: np.random.Generator) -> list[float]:
    """Fit F_phi of the one-member ``rep`` in place to its frozen E_theta on ``train`` (eq 6-8 only, through
    ``StackedRepresentation.state_action_losses``); the mean L_SA per epoch.

    E_theta is not modified (no gradient reaches it: z(s) and z(s') are computed once under ``no_grad``); the
    target is E_theta's own z(s') whatever ``dynamics_target`` (the exported encoder is fixed, so a target
    encoder would only lag behind it).
    """
    if epochs <= 0:
        return []
    device = rep.obs_mean.device

    def tensor(x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float32, device=device)[None]

    with torch.no_grad():
        z, z_next = rep.z(tensor(train.observations)), rep.z(tensor(train.next_observations))
    actions = tensor(train.actions)
    params = list(rep.dynamics.parameters())
    for p in params:
        p.requires_grad_(True)
    optimiser = torch.optim.Adam(params, lr=cfg.learning_rate)
    history = []
    for epoch in range(epochs):
        total, steps = 0.0, 0
        for rows in permutation_batches(len(train), cfg.batch_size, rng):
            index = torch.as_tensor(rows, device=device)
            a = actions[:, index]
            cycle = derangement(len(rows), rng)
            wrong = torch.cat([a[:, torch.as_tensor(w, device=device)]
                               for w in cycle_powers(cycle, wrong_action_count(cfg))], dim=1)
            loss = rep.state_action_losses(z[:, index], z_next[:, index], a, wrong, cfg, fused=False)
            loss = loss["state_action_total"].sum()
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            total, steps = total + loss.item(), steps + 1
        history.append(total / steps)
        check_finite(history[-1], what="final F_phi fit loss state_action_total", where=f"epoch {epoch}", epoch=epoch)
    for p in params:
        p.requires_grad_(False)
    return history
