"""The readable reference of ``fdrl.representation``: one client's E_theta and F_phi as plain ``nn.Module``s,
``torch.optim.Adam``, one step at a time (section 3.4.1, 4.1; eq 1-8).

Tests check the fast path against it: ``StackedRepresentation`` (K members, ``baddbmm``) and ``ClientStack``
(masked Adam over N clients, optionally compiled) follow it to float rounding; ``benchmarks/
representation_throughput.py`` times it as the naive per-client baseline. Options beyond the paper
(``output_norm``, ``dynamics_target``, ``dynamics_shapes_encoder``, ``wrong_action_form``) are checked by hand
in ``tests/test_representation_options.py`` instead.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from fdrl.config import RepresentationSection
from fdrl.data import Transitions
from fdrl.envs import ACTION_DIM, OBS_DIM
from fdrl.representation.dynamics import state_action_losses
from fdrl.representation.final_fit import fit_dynamics
from fdrl.representation.local_training import EpochPlan, validation_diagnostics
from fdrl.representation.model import LOSS_TERMS, StackedRepresentation, load_representation, save_representation
from fdrl.representation.priors import state_losses


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int) -> nn.Sequential:
    """Linear/ReLU layers ``in_dim -> hidden... -> out_dim`` (no activation on the output)."""
    sizes = [in_dim, *hidden, out_dim]
    layers: list[nn.Module] = []
    for k in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[k], sizes[k + 1]))
        if k < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class StateEncoder(nn.Module):
    """E_theta: s -> z(s) (section 4.1), with a fixed input standardisation held in buffers."""

    def __init__(self, obs_dim: int = OBS_DIM, hidden: Sequence[int] = (64, 64), latent_dim: int = 16):
        super().__init__()
        self.net = mlp(obs_dim, hidden, latent_dim)
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net((obs - self.obs_mean) / self.obs_std)


class DynamicsModule(nn.Module):
    """F_phi: (z(s), a) -> z_hat(s, a) = z(s, a) (section 3.4.1); ``residual`` adds z(s) to the output."""

    def __init__(self, latent_dim: int = 16, action_dim: int = ACTION_DIM, hidden: Sequence[int] = (64, 64),
                 residual: bool = False):
        super().__init__()
        self.net = mlp(latent_dim + action_dim, hidden, latent_dim)
        self.residual = residual

    @property
    def form(self) -> str:
        return "residual" if self.residual else "paper"

    def forward(self, z: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        out = self.net(torch.cat([z, action], dim=-1))
        return z + out if self.residual else out


def build_networks(cfg: RepresentationSection) -> tuple[StateEncoder, DynamicsModule]:
    """Freshly initialised E_theta and F_phi for ``cfg`` (PyTorch's default Linear init, global RNG)."""
    encoder = StateEncoder(OBS_DIM, cfg.encoder_hidden, cfg.latent_dim)
    dynamics = DynamicsModule(cfg.latent_dim, ACTION_DIM, cfg.dynamics_hidden, cfg.dynamics_form == "residual")
    return encoder, dynamics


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


# ----------------------------------------------------------------------------- to and from the representation object


def _linears(module: nn.Module) -> list[nn.Linear]:
    return [m for m in module.net if isinstance(m, nn.Linear)]


def from_modules(encoder: StateEncoder, dynamics: DynamicsModule) -> StackedRepresentation:
    """The one-member ``StackedRepresentation`` holding copies of ``encoder`` and ``dynamics``."""
    enc, dyn = _linears(encoder), _linears(dynamics)
    cfg = RepresentationSection(latent_dim=enc[-1].out_features, encoder_hidden=[lin.out_features for lin in enc[:-1]],
                                dynamics_hidden=[lin.out_features for lin in dyn[:-1]], dynamics_form=dynamics.form)
    rep = StackedRepresentation([torch.Generator()], cfg)
    with torch.no_grad():
        for target, source in ((rep.encoder, encoder), (rep.dynamics, dynamics)):
            for name, p in target.named_parameters():
                p[0].copy_(source.state_dict()[name])
        rep.obs_mean[0, 0].copy_(encoder.obs_mean)
        rep.obs_std[0, 0].copy_(encoder.obs_std)
    return rep


def to_modules(rep: StackedRepresentation, k: int = 0) -> tuple[StateEncoder, DynamicsModule]:
    """Member k of ``rep`` as reference modules (eval mode) holding copies of its tensors."""
    encoder, dynamics = build_networks(rep.cfg)
    dynamics.residual = rep.residual
    tensors = rep.member_tensors(k)
    encoder.load_state_dict({n.removeprefix("encoder."): v for n, v in tensors.items() if n.startswith("encoder.")})
    dynamics.load_state_dict({n.removeprefix("dynamics."): v for n, v in tensors.items() if n.startswith("dynamics.")})
    return encoder.eval(), dynamics.eval()


def save_modules(path: Path | str, encoder: StateEncoder, dynamics: DynamicsModule) -> None:
    """Write reference modules as an encoder file (``model.save_representation``)."""
    save_representation(path, from_modules(encoder, dynamics))


def load_modules(path: Path | str) -> tuple[StateEncoder, DynamicsModule]:
    """An encoder file (``model.load_representation``) as reference modules."""
    return to_modules(load_representation([path]))


def fit_modules(encoder: StateEncoder, dynamics: DynamicsModule, train: Transitions, cfg: RepresentationSection,
                epochs: int, rng: np.random.Generator) -> list[float]:
    """``final_fit.fit_dynamics`` on reference modules: ``dynamics`` is fitted in place to the frozen ``encoder``."""
    rep = from_modules(encoder, dynamics)
    history = fit_dynamics(rep, train, cfg, epochs, rng)
    dynamics.load_state_dict(to_modules(rep)[1].state_dict())
    return history


def module_diagnostics(encoder: StateEncoder, dynamics: DynamicsModule, split: Transitions,
                       rng: np.random.Generator) -> dict[str, float]:
    """``local_training.validation_diagnostics`` of reference modules."""
    return validation_diagnostics(from_modules(encoder, dynamics), split, rng)
