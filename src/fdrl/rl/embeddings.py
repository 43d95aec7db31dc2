"""The representation inputs of the agents, stacked over K agents: z(s) = E_theta(s), z(s, a) = F_phi(z(s), a).

Built either from the frozen encoder files that pretraining writes (``layout.encoder(method, task, seed)``,
the encoder file contract: safetensors with ``encoder.net.<i>.weight|bias``, ``encoder.obs_mean``,
``encoder.obs_std``, ``dynamics.net.<i>.weight|bias`` and metadata ``dynamics_form``), or freshly
initialised and trainable (the ``local`` end-to-end baseline). Different agents may hold different
encoders (one per task): their weights are stacked like every other network here.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from torch import nn

from fdrl.config import RepresentationSection
from fdrl.data import Transitions
from fdrl.envs import ACTION_DIM, OBS_DIM
from fdrl.errors import ConfigError, DataError
from fdrl.nn.stacked import StackedMLP
from fdrl.representation.networks import load_representation

EMBEDDING_STD_FLOOR = 1e-3
"""``standardise_embeddings`` divides by max(std, this): a dimension constant on the offline rows is not blown up."""


class StackedRepresentation(nn.Module):
    """K pairs (E_theta, F_phi). ``z(obs [K,B,39]) -> [K,B,D]``; ``z_sa(z, a) -> [K,B,D]``."""

    def __init__(self, generators: Sequence[torch.Generator], cfg: RepresentationSection) -> None:
        super().__init__()
        K, D = len(generators), cfg.latent_dim
        self.encoder = StackedMLP.seeded(generators, [OBS_DIM, *cfg.encoder_hidden, D])
        self.dynamics = StackedMLP.seeded(generators, [D + ACTION_DIM, *cfg.dynamics_hidden, D])
        self.register_buffer("obs_mean", torch.zeros(K, 1, OBS_DIM))
        self.register_buffer("obs_std", torch.ones(K, 1, OBS_DIM))
        self.residual = cfg.dynamics_form == "residual"
        self.latent_dim = D

    def z(self, obs: torch.Tensor) -> torch.Tensor:
        """State embedding z(s) (E_theta applied to the standardised observation)."""
        return self.encoder((obs - self.obs_mean) / self.obs_std)

    def z_sa(self, z: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """State-action embedding z(s, a) = F_phi([z(s), a]) (plus z(s) in the residual form)."""
        out = self.dynamics(torch.cat([z, action], dim=-1))
        return z + out if self.residual else out

    def freeze(self) -> StackedRepresentation:
        """Make every parameter constant (Algorithm 2: encoder parameters never change)."""
        for p in self.parameters():
            p.requires_grad_(False)
        return self


def _linears(module: nn.Module) -> list[nn.Linear]:
    return [m for m in module.net if isinstance(m, nn.Linear)]


def load_frozen(paths: Sequence[Path], device: torch.device | str = "cpu") -> StackedRepresentation:
    """Stack the frozen encoder files ``paths`` (one per agent); the architecture is read from the files."""
    pairs = [load_representation(p, "cpu") for p in paths]
    forms = {dynamics.form for _, dynamics in pairs}
    if len(forms) != 1:
        raise DataError(f"encoder files {', '.join(map(str, paths))} mix dynamics forms {sorted(forms)}; "
                        f"pretrain with one representation.dynamics_form")
    encoder0, dynamics0 = pairs[0]
    arch = RepresentationSection(
        latent_dim=_linears(encoder0)[-1].out_features,
        encoder_hidden=[lin.out_features for lin in _linears(encoder0)[:-1]],
        dynamics_hidden=[lin.out_features for lin in _linears(dynamics0)[:-1]], dynamics_form=forms.pop())
    rep = StackedRepresentation([torch.Generator() for _ in paths], arch)
    with torch.no_grad():
        for k, ((encoder, dynamics), path) in enumerate(zip(pairs, paths, strict=True)):
            for stacked, module in ((rep.encoder, encoder), (rep.dynamics, dynamics)):
                # nn.Sequential's names (net.0.weight, ...) and nn.Linear's layout: the stack's member layout
                state = {name: v for name, v in module.state_dict().items() if name.startswith("net.")}
                if {n: v.shape for n, v in state.items()} != {n: v.shape[1:] for n, v in stacked.state_dict().items()}:
                    raise DataError(f"{path}: its layer shapes differ from {paths[0]}'s; the encoders of one "
                                    f"method must share an architecture: rerun `fdrl pretrain`")
                for name, p in stacked.named_parameters():
                    p[k].copy_(state[name])
            rep.obs_mean[k, 0].copy_(encoder.obs_mean)
            rep.obs_std[k, 0].copy_(encoder.obs_std)
    return rep.freeze().to(device)


def _masked_moments(x: torch.Tensor, rows: torch.Tensor, counts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-member mean and (unbiased) std over the rows ``rows [K, B]`` marks of ``x [K, B, D]``."""
    weight = rows[..., None].to(x.dtype)
    mean = (x * weight).sum(1) / counts[:, None]
    var = ((x - mean[:, None]).square() * weight).sum(1) / (counts[:, None] - 1)
    return mean, var.sqrt()


@torch.no_grad()
def standardise_embeddings(rep: StackedRepresentation, tables: Sequence[Transitions]) -> StackedRepresentation:
    """``rl.standardise_embeddings``: z(s) and z(s, a) of agent k standardised over ``tables[k]``, in the weights.

    With m, s the per-dimension mean and std (floored at ``EMBEDDING_STD_FLOOR``) of agent k's z(s) over its
    task's offline rows ``tables[k]``, and m', s' those of its z(s, a): E_theta's last layer (W, b) becomes
    (W / s, (b - m) / s), so it outputs (z - m) / s; F_phi's first layer, whose z columns W_z read that output,
    becomes (W_z diag(s), b + W_z m), so F_phi still sees z; F_phi's last layer becomes (W / s', (b - m') / s').
    Exact in real arithmetic; the forward pass, its cost and the checkpoint layout are those of the unscaled
    networks. ``rep`` is modified in place and returned. F_phi's paper form only: the residual form adds z(s) to
    its output outside any layer.
    """
    if rep.residual:
        raise ConfigError("rl.standardise_embeddings folds the scaling into F_phi's layers, which the residual form "
                          "z + MLP([z, a]) of these encoder files cannot hold: pretrain with "
                          "representation.dynamics_form = paper, or set rl.standardise_embeddings = false")
    K, D = rep.obs_mean.shape[0], rep.latent_dim
    if len(tables) != K:
        raise ValueError(f"standardise_embeddings needs one offline table per agent ({K}), got {len(tables)}")
    device = rep.obs_mean.device
    # one forward for all agents: member k reads agent k's rows, zero-padded to the longest table and masked out
    counts = torch.tensor([len(t) for t in tables], dtype=torch.float32, device=device)
    rows = torch.arange(int(counts.max()), device=device)[None, :] < counts[:, None]  # [K, B]
    obs, actions = (torch.nn.utils.rnn.pad_sequence(
        [torch.as_tensor(getattr(t, name), dtype=torch.float32, device=device) for t in tables], batch_first=True)
        for name in ("observations", "actions"))
    z = rep.z(obs)
    z_sa = rep.z_sa(z, actions)
    mean, std = _masked_moments(z, rows, counts)  # each [K, D]
    mean_sa, std_sa = _masked_moments(z_sa, rows, counts)
    std, std_sa = std.clamp_min(EMBEDDING_STD_FLOOR), std_sa.clamp_min(EMBEDDING_STD_FLOOR)
    encoder_out, dynamics_in, dynamics_out = rep.encoder.linears[-1], rep.dynamics.linears[0], rep.dynamics.linears[-1]
    reads_z = dynamics_in.weight[:, :, :D]  # [K, hidden, D]: the z(s) columns of [z, a]
    dynamics_in.bias.add_(torch.einsum("khd,kd->kh", reads_z, mean))
    reads_z.mul_(std[:, None, :])
    encoder_out.weight.div_(std[:, :, None])
    encoder_out.bias.sub_(mean).div_(std)
    dynamics_out.weight.div_(std_sa[:, :, None])
    dynamics_out.bias.sub_(mean_sa).div_(std_sa)
    return rep
