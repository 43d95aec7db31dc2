"""The representation inputs of the agents, stacked over K agents: z(s) = E_theta(s), z(s, a) = F_phi(z(s), a).

The agents read one ``fdrl.representation.model.StackedRepresentation``: frozen, stacked straight from the encoder
files pretraining writes (``load_frozen`` = ``model.load_representation``, the encoder file contract), or freshly
initialised and trainable (the ``local`` end-to-end baseline). Different agents may hold different encoders (one
per task): their weights are stacked like every other network here. This module adds
``standardise_embeddings`` (``rl.standardise_embeddings``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from fdrl.data import Transitions
from fdrl.errors import ConfigError
from fdrl.representation.model import StackedRepresentation
from fdrl.representation.model import load_representation as load_frozen

__all__ = ["EMBEDDING_STD_FLOOR", "StackedRepresentation", "load_frozen", "standardise_embeddings"]

EMBEDDING_STD_FLOOR = 1e-3
"""``standardise_embeddings`` divides by max(std, this): a dimension constant on the offline rows is not blown up."""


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
    if rep.output_norm != "none":
        raise ConfigError("rl.standardise_embeddings folds the scaling into the layers, which cannot pass through "
                          "the encoders' representation.output_norm; pretrain with output_norm = none, or set "
                          "rl.standardise_embeddings = false")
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
