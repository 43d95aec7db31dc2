"""The state-action objective: latent dynamics (eq 6) and wrong-action contrast (eq 7), summed in eq 8.

Inputs are [..., B, D] tensors; each loss is the mean over the B samples (one value per leading index).
The caller passes z(s) and z(s') detached (the stop-gradient of section 3.4.1), so eq 6-8 train F_phi only.

``representation.wrong_action_cosine`` picks the vectors whose cosines eq 7 compares: ``absolute`` = the
embeddings themselves, as eq 7 is written; ``displacement`` = each minus z(s), i.e. the predicted change
z_hat(s, a) - z(s) against the actual one z(s') - z(s). When a step moves z by a small fraction of its norm, every
absolute cosine is within rounding of 1, so eq 7 sits at ln 2 with no gradient; the displacement cosines do not
depend on that offset (docs/experiments/embedding-scale-2026-12-21.md).

``representation.wrong_action_form = infonce`` (ours) replaces eq 7 by InfoNCE over K wrong actions: per sample,
the logits are cos(z_hat(s, a), z(s')) / T and cos(z_hat(s, a~_j), z(s')) / T for j = 1..K (the same cosine
choice), and the loss is -log of the true prediction's softmax entry. Its chance level, every logit equal, is
ln(K + 1) (eq 7's is -log(1/2 + eps) = ln 2); ``wrong_action_chance`` gives it for ``diagnose``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from fdrl.config import RepresentationSection

STATE_ACTION_TERMS = ("dynamics", "wrong_action")
COSINE_EPS = 1e-8
"""Lower bound on each norm in the cosine similarity (as torch.nn.functional.cosine_similarity)."""


def cosine(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """cos(x, y) = <x, y> / (max(||x||, eps) max(||y||, eps)) over the last dim."""
    norms = (torch.linalg.vector_norm(x, dim=-1).clamp_min(COSINE_EPS)
             * torch.linalg.vector_norm(y, dim=-1).clamp_min(COSINE_EPS))
    return (x * y).sum(-1) / norms


def latent_dynamics_loss(z_pred: torch.Tensor, z_next: torch.Tensor) -> torch.Tensor:
    """Eq 6: E[||z(s') - z_hat(s, a)||_2^2]."""
    return (z_next - z_pred).square().sum(-1).mean(-1)


def wrong_action_margin(z_pred: torch.Tensor, z_pred_wrong: torch.Tensor, z_next: torch.Tensor,
                        origin: torch.Tensor | None = None) -> torch.Tensor:
    """Eq 7's cos(z_hat(s,a), z(s')) - cos(z_hat(s,a~), z(s')) per sample, of each vector minus ``origin`` if given."""
    if origin is not None:
        z_pred, z_pred_wrong, z_next = z_pred - origin, z_pred_wrong - origin, z_next - origin
    return cosine(z_pred, z_next) - cosine(z_pred_wrong, z_next)


def wrong_action_loss(z_pred: torch.Tensor, z_pred_wrong: torch.Tensor, z_next: torch.Tensor, temperature: float,
                      eps: float, origin: torch.Tensor | None = None) -> torch.Tensor:
    """Eq 7: E[-log(sigmoid(margin / T) + eps)], margin = ``wrong_action_margin``; origin z(s) = displacement."""
    margin = wrong_action_margin(z_pred, z_pred_wrong, z_next, origin)
    return -torch.log(torch.sigmoid(margin / temperature) + eps).mean(-1)


def wrong_action_infonce(z_pred: torch.Tensor, z_pred_wrong: Sequence[torch.Tensor], z_next: torch.Tensor,
                         temperature: float, origin: torch.Tensor | None = None) -> torch.Tensor:
    """InfoNCE over K wrong actions: E[logsumexp_j(c_j / T) - c_0 / T], c_0 = cos(z_hat(s,a), z(s')), c_j =
    cos(z_hat(s,a~_j), z(s')) for the K tensors of ``z_pred_wrong``; each vector minus ``origin`` if given."""
    if origin is not None:
        z_pred, z_next = z_pred - origin, z_next - origin
        z_pred_wrong = [w - origin for w in z_pred_wrong]
    logits = torch.stack([cosine(z, z_next) for z in (z_pred, *z_pred_wrong)], dim=-1) / temperature
    return (torch.logsumexp(logits, dim=-1) - logits[..., 0]).mean(-1)


def wrong_action_count(cfg: RepresentationSection) -> int:
    """Wrong actions per sample: 1 for eq 7, ``wrong_action_count`` K for InfoNCE."""
    return cfg.wrong_action_count if cfg.wrong_action_form == "infonce" else 1


def wrong_action_chance(cfg: RepresentationSection) -> float:
    """The wrong-action loss at no preference for the true action: -log(1/2 + eps) (eq 7), ln(K + 1) (InfoNCE)."""
    if cfg.wrong_action_form == "infonce":
        return math.log(cfg.wrong_action_count + 1)
    return -math.log(0.5 + cfg.contrastive_eps)


def state_action_losses(z: torch.Tensor, z_pred: torch.Tensor, z_pred_wrong: torch.Tensor | Sequence[torch.Tensor],
                        z_next: torch.Tensor, cfg: RepresentationSection) -> dict[str, torch.Tensor]:
    """Eq 6, eq 7 and their weighted sum ``state_action_total`` (eq 8); z = z(s), z_next = z(s').

    ``z_pred_wrong``: F_phi's prediction for the wrong action (eq 7), or K of them (``wrong_action_form =
    infonce``). The caller detaches z(s') (and z(s) unless ``dynamics_shapes_encoder``).
    """
    origin = z if cfg.wrong_action_cosine == "displacement" else None
    wrong = [z_pred_wrong] if isinstance(z_pred_wrong, torch.Tensor) else list(z_pred_wrong)
    dynamics = latent_dynamics_loss(z_pred, z_next)  # first: autograd's order of accumulation, so the bits, follow it
    if cfg.wrong_action_form == "infonce":
        contrast = wrong_action_infonce(z_pred, wrong, z_next, cfg.contrastive_temperature, origin)
    else:
        contrast = wrong_action_loss(z_pred, wrong[0], z_next, cfg.contrastive_temperature, cfg.contrastive_eps,
                                     origin)
    terms = {"dynamics": dynamics, "wrong_action": contrast}
    total = cfg.weight_dynamics * terms["dynamics"] + cfg.weight_wrong_action * terms["wrong_action"]
    return terms | {"state_action_total": total}
