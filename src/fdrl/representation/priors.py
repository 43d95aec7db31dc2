"""The state objective: Robotics Priors (eq 1-4) and VICReg variance, weighted into L_state (eq 5).

Every function takes tensors whose last two dims are [B, D] (actions [B, A], rewards [B]) and returns
the mean over the B samples, so a leading stack dimension [N, B, D] gives one loss per client [N].
Pairs (t1, t2) are row i of the first and of the second batch. Delta z_t = z(s_{t+1}) - z(s_t).
"""

from __future__ import annotations

import torch

from fdrl.config import RepresentationSection

STATE_TERMS = ("temporal", "proportionality", "repeatability", "causality", "variance")


def _sq_dist(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """||x - y||_2^2 over the last dim."""
    return (x - y).square().sum(-1)


def action_kernel(a1: torch.Tensor, a2: torch.Tensor, beta: float) -> torch.Tensor:
    """exp(-beta ||a_t1 - a_t2||_2^2), the continuous-action similarity of eq 2-4 (Botteghi et al. 2021)."""
    return torch.exp(-beta * _sq_dist(a1, a2))


def temporal_coherence(dz: torch.Tensor, a: torch.Tensor, alpha: float) -> torch.Tensor:
    """Eq 1: E[(||Delta z_t||_1 exp(-alpha ||a_t||_1))^2]."""
    return (dz.abs().sum(-1) * torch.exp(-alpha * a.abs().sum(-1))).square().mean(-1)


def proportionality(dz1: torch.Tensor, dz2: torch.Tensor, a1: torch.Tensor, a2: torch.Tensor,
                    beta: float) -> torch.Tensor:
    """Eq 2: E[(||Delta z_t2||_2 - ||Delta z_t1||_2)^2 exp(-beta ||a_t1 - a_t2||_2^2)]."""
    gap = torch.linalg.vector_norm(dz2, dim=-1) - torch.linalg.vector_norm(dz1, dim=-1)
    return (gap.square() * action_kernel(a1, a2, beta)).mean(-1)


def repeatability(z1: torch.Tensor, z2: torch.Tensor, dz1: torch.Tensor, dz2: torch.Tensor, a1: torch.Tensor,
                  a2: torch.Tensor, beta: float) -> torch.Tensor:
    """Eq 3: E[||Delta z_t2 - Delta z_t1||_2^2 exp(-||z_t2 - z_t1||_2^2) exp(-beta ||a_t1 - a_t2||_2^2)]."""
    return (_sq_dist(dz2, dz1) * torch.exp(-_sq_dist(z2, z1)) * action_kernel(a1, a2, beta)).mean(-1)


def causality(z1: torch.Tensor, z2: torch.Tensor, a1: torch.Tensor, a2: torch.Tensor, beta: float,
              pair_mask: torch.Tensor | None = None) -> torch.Tensor:
    """Eq 4: E[exp(-||z_t2 - z_t1||_2^2) exp(-beta ||a_t1 - a_t2||_2^2)].

    With ``pair_mask`` (bool [..., B]) the expectation runs over the masked pairs only (0 if none):
    the reward-masked variant of Jonschkowski & Brock (2015) passes ``r_t1 != r_t2``.
    """
    term = torch.exp(-_sq_dist(z2, z1)) * action_kernel(a1, a2, beta)
    if pair_mask is None:
        return term.mean(-1)
    mask = pair_mask.to(term.dtype)
    return (term * mask).sum(-1) / mask.sum(-1).clamp(min=1.0)


def variance(z: torch.Tensor, gamma: float = 1.0, eps: float = 1e-4) -> torch.Tensor:
    """VICReg variance term: mean over dims j of relu(gamma - sqrt(Var_j(z) + eps)), Var unbiased over B."""
    std = torch.sqrt(z.var(dim=-2, unbiased=True) + eps)
    return torch.relu(gamma - std).mean(-1)


def state_losses(z1: torch.Tensor, z1_next: torch.Tensor, z2: torch.Tensor, z2_next: torch.Tensor,
                 a1: torch.Tensor, a2: torch.Tensor, r1: torch.Tensor, r2: torch.Tensor,
                 cfg: RepresentationSection) -> dict[str, torch.Tensor]:
    """Each prior of eq 1-4, the variance term on z(s_t1), and their weighted sum ``state_total`` (eq 5)."""
    dz1, dz2 = z1_next - z1, z2_next - z2
    mask = (r1 != r2) if cfg.causality_variant == "reward_masked" else None
    terms = {
        "temporal": temporal_coherence(dz1, a1, cfg.temporal_alpha),
        "proportionality": proportionality(dz1, dz2, a1, a2, cfg.action_beta),
        "repeatability": repeatability(z1, z2, dz1, dz2, a1, a2, cfg.action_beta),
        "causality": causality(z1, z2, a1, a2, cfg.action_beta, mask),
        "variance": variance(z1, cfg.variance_gamma, cfg.variance_eps),
    }
    weights = {"temporal": cfg.weight_temporal, "proportionality": cfg.weight_proportionality,
               "repeatability": cfg.weight_repeatability, "causality": cfg.weight_causality,
               "variance": cfg.weight_variance}
    total = sum(weights[k] * terms[k] for k in STATE_TERMS)
    return terms | {"state_total": total}
