"""Eq 1-8 with hand-derived gradients: the fast path of ``ClientStack`` (no autograd graph per step).

The loss values are those of ``priors.state_losses`` and ``dynamics.state_action_losses`` (the
readable definitions); tests check values and gradients against autograd on those functions. Shapes
as there: [..., B, D] in, [...] per-client means out; gradients are d(weighted total)/d input.
Notation: dz = z' - z, w = z_t2 - z_t1, u = dz_t2 - dz_t1, k_a = exp(-beta ||a_t1 - a_t2||^2),
k_t = exp(-alpha ||a_t1||_1), e_z = exp(-||w||^2).
"""

from __future__ import annotations

import torch

from fdrl.config import RepresentationSection
from fdrl.representation.dynamics import COSINE_EPS

LossesAndGrads = tuple[dict[str, torch.Tensor], tuple[torch.Tensor, ...]]


def _safe_inverse(x: torch.Tensor) -> torch.Tensor:
    """1/x, and 0 where x is 0 (autograd's convention for the derivative of a norm at 0)."""
    return torch.where(x > 0, 1.0 / x, torch.zeros_like(x))


def state_losses_and_grads(z1: torch.Tensor, z1_next: torch.Tensor, z2: torch.Tensor, z2_next: torch.Tensor,
                           a1: torch.Tensor, a2: torch.Tensor, r1: torch.Tensor, r2: torch.Tensor,
                           cfg: RepresentationSection) -> LossesAndGrads:
    """The terms of eq 1-5 and d L_state / d (z1, z1_next, z2, z2_next)."""
    batch, dim = z1.shape[-2], z1.shape[-1]
    dz1, dz2 = z1_next - z1, z2_next - z2
    k_a = torch.exp(-cfg.action_beta * (a1 - a2).square().sum(-1))
    k_t = torch.exp(-cfg.temporal_alpha * a1.abs().sum(-1))

    # eq 1: mean (||dz1||_1 k_t)^2
    scaled = dz1.abs().sum(-1) * k_t
    temporal = scaled.square().mean(-1)
    g_dz1 = ((2.0 * cfg.weight_temporal / batch) * scaled * k_t).unsqueeze(-1) * torch.sign(dz1)

    # eq 2: mean (||dz2|| - ||dz1||)^2 k_a
    n1, n2 = torch.linalg.vector_norm(dz1, dim=-1), torch.linalg.vector_norm(dz2, dim=-1)
    gap = n2 - n1
    proportionality = (gap.square() * k_a).mean(-1)
    c_prop = (2.0 * cfg.weight_proportionality / batch) * gap * k_a
    g_dz1 = g_dz1 - (c_prop * _safe_inverse(n1)).unsqueeze(-1) * dz1
    g_dz2 = (c_prop * _safe_inverse(n2)).unsqueeze(-1) * dz2

    # eq 3: mean ||u||^2 e_z k_a
    u, w = dz2 - dz1, z2 - z1
    u_sq = u.square().sum(-1)
    e_z = torch.exp(-w.square().sum(-1))
    pair = e_z * k_a
    repeatability = (u_sq * pair).mean(-1)
    c_rep = ((2.0 * cfg.weight_repeatability / batch) * pair).unsqueeze(-1) * u
    g_dz1, g_dz2 = g_dz1 - c_rep, g_dz2 + c_rep
    g_w = (-(2.0 * cfg.weight_repeatability / batch) * u_sq * pair).unsqueeze(-1) * w

    # eq 4: mean e_z k_a (over pairs with r1 != r2 for the reward-masked variant)
    if cfg.causality_variant == "reward_masked":
        mask = (r1 != r2).to(pair.dtype)
        count = mask.sum(-1, keepdim=True).clamp(min=1.0)
        causality = (pair * mask).sum(-1) / count.squeeze(-1)
        weight = mask / count
    else:
        causality = pair.mean(-1)
        weight = torch.full_like(pair, 1.0 / batch)
    g_w = g_w + (-2.0 * cfg.weight_causality * weight * pair).unsqueeze(-1) * w

    # VICReg variance on z1: mean_j relu(gamma - sqrt(var_j + eps))
    centred = z1 - z1.mean(-2, keepdim=True)
    std = torch.sqrt(centred.square().sum(-2) / (batch - 1) + cfg.variance_eps)
    shortfall = cfg.variance_gamma - std
    variance = torch.relu(shortfall).mean(-1)
    c_var = -(cfg.weight_variance / dim) * (shortfall > 0).to(std.dtype) / (std * (batch - 1))
    g_var = c_var.unsqueeze(-2) * centred

    terms = {"temporal": temporal, "proportionality": proportionality, "repeatability": repeatability,
             "causality": causality, "variance": variance}
    terms["state_total"] = (cfg.weight_temporal * temporal + cfg.weight_proportionality * proportionality
                            + cfg.weight_repeatability * repeatability + cfg.weight_causality * causality
                            + cfg.weight_variance * variance)
    return terms, (g_var - g_dz1 - g_w, g_dz1, g_w - g_dz2, g_dz2)


def _cosine_and_grad(x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """cos(x, y) as ``dynamics.cosine`` computes it, and d cos / d x."""
    norm_x = torch.linalg.vector_norm(x, dim=-1, keepdim=True)
    nx = norm_x.clamp_min(COSINE_EPS)
    ny = torch.linalg.vector_norm(y, dim=-1, keepdim=True).clamp_min(COSINE_EPS)
    cos = (x * y).sum(-1, keepdim=True) / (nx * ny)
    grad = y / (nx * ny) - (norm_x > COSINE_EPS).to(x.dtype) * cos * x / (nx * nx)
    return cos.squeeze(-1), grad


def state_action_losses_and_grads(z_pred: torch.Tensor, z_pred_wrong: torch.Tensor, z_next: torch.Tensor,
                                  cfg: RepresentationSection) -> LossesAndGrads:
    """The terms of eq 6-8 and d L_SA / d (z_pred, z_pred_wrong); z_next is a constant (stop-gradient)."""
    batch = z_pred.shape[-2]
    error = z_pred - z_next
    dynamics = error.square().sum(-1).mean(-1)
    g_pred = (2.0 * cfg.weight_dynamics / batch) * error

    cos_true, d_true = _cosine_and_grad(z_pred, z_next)
    cos_wrong, d_wrong = _cosine_and_grad(z_pred_wrong, z_next)
    sig = torch.sigmoid((cos_true - cos_wrong) / cfg.contrastive_temperature)
    wrong_action = -torch.log(sig + cfg.contrastive_eps).mean(-1)
    d_margin = (-(cfg.weight_wrong_action / (batch * cfg.contrastive_temperature)) * sig * (1.0 - sig)
                / (sig + cfg.contrastive_eps)).unsqueeze(-1)
    terms = {"dynamics": dynamics, "wrong_action": wrong_action,
             "state_action_total": cfg.weight_dynamics * dynamics + cfg.weight_wrong_action * wrong_action}
    return terms, (g_pred + d_margin * d_true, -d_margin * d_wrong)
