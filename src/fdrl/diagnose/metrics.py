"""The numbers of ``fdrl diagnose``: pure functions, torch or numpy in, floats out, each checkable by hand.

Every function reads one client's held-out rows (states s, actions a, next states s') pushed through its
exported pair: z = z(s) = E_theta(s), z_next = z(s'), z_pred = z(s, a) = F_phi(z, a) (section 3.4.1).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence

import torch

from fdrl.representation.dynamics import wrong_action_infonce, wrong_action_loss, wrong_action_margin

WRONG_ACTION_FORMS = ("paper", "infonce")
"""``representation.wrong_action_form``: eq 7 with one wrong action, or InfoNCE over K wrong actions."""


def _mean_norm(x: torch.Tensor) -> float:
    return float(torch.linalg.vector_norm(x, dim=-1).mean())


def input_scale(states: torch.Tensor, z: torch.Tensor, z_sa: torch.Tensor) -> dict[str, float]:
    """What TD3 reads beside s (Algorithm 2 concatenates [s, z(s), z(s, a)]): the mean L2 norms and their ratios
    to the state's, ``z_scale`` = E||z(s)|| / E||s|| and ``z_sa_scale`` = E||z(s, a)|| / E||s||."""
    s, zn, zsan = _mean_norm(states), _mean_norm(z), _mean_norm(z_sa)
    return {"state_norm": s, "z_norm": zn, "z_sa_norm": zsan, "z_scale": zn / s if s > 0 else math.inf,
            "z_sa_scale": zsan / s if s > 0 else math.inf}


def within_task_spread(z: torch.Tensor) -> dict[str, float]:
    """How much z(s) varies over one task's states. ``z_std``: the mean over dimensions of each dimension's std
    (unbiased, as eq 5 and the round logs' ``val_z_std``); ``z_spread``: the RMS distance of z to its mean,
    sqrt(sum_j var_j), over the norm of that mean: small when z is mostly one constant offset."""
    var = z.var(0)
    mean_norm = float(torch.linalg.vector_norm(z.mean(0)))
    spread = float(var.sum().sqrt())
    return {"z_std": float(var.sqrt().mean()), "z_spread": spread / mean_norm if mean_norm > 0 else math.inf}


def dynamics_ratio(z: torch.Tensor, z_pred: torch.Tensor, z_next: torch.Tensor) -> dict[str, float]:
    """Eq 6 held out against the trivial predictor z(s') ~ z(s): ``mse_ratio`` = E||z_pred - z'||^2 / E||z - z'||^2
    (below 1: F_phi predicts the next latent better than not moving)."""
    mse = float((z_pred - z_next).square().sum(-1).mean())
    trivial = float((z - z_next).square().sum(-1).mean())
    return {"mse": mse, "trivial_mse": trivial, "mse_ratio": mse / trivial if trivial > 0 else math.inf}


def wrong_action_chance(form: str, count: int = 1, eps: float = 0.0) -> float:
    """The wrong-action loss of an F_phi that ignores the action (every cosine equal): eq 7's -log(sigmoid(0) + eps)
    = ln 2 (to 2 eps), or InfoNCE's ln(K + 1) over the true action and ``count`` = K wrong ones."""
    if form == "paper":
        return -math.log(0.5 + eps)
    if form == "infonce":
        return math.log(count + 1)
    raise ValueError(f"wrong-action form {form!r}, expected one of {', '.join(WRONG_ACTION_FORMS)}")


def wrong_action_heldout(z_pred: torch.Tensor, z_pred_wrong: torch.Tensor, z_next: torch.Tensor, form: str,
                         temperature: float, eps: float, origin: torch.Tensor | None = None) -> dict[str, float]:
    """The wrong-action loss on held-out rows, with ``z_pred_wrong`` [K, B, D] the predictions under K wrong
    actions (K = 1 for eq 7 as written), and its ties.

    ``loss``: eq 7 (``paper``, K = 1) or InfoNCE over the K wrong actions; ``ties``: the fraction of (row, wrong
    action) pairs whose two cosines are equal in float32 (margin exactly 0: no gradient, no preference);
    ``accuracy``: of the untied pairs, the fraction where the true action's cosine is the larger (0.5 = chance).
    """
    if form == "paper":
        if z_pred_wrong.shape[0] != 1:
            raise ValueError(f"eq 7 as written takes one wrong action per row, got {z_pred_wrong.shape[0]}")
        loss = float(wrong_action_loss(z_pred, z_pred_wrong[0], z_next, temperature, eps, origin))
    else:
        loss = float(wrong_action_infonce(z_pred, list(z_pred_wrong), z_next, temperature, origin))
    margin = wrong_action_margin(z_pred[None], z_pred_wrong, z_next[None], None if origin is None else origin[None])
    tied = margin == 0
    untied = margin[~tied]
    accuracy = float((untied > 0).float().mean()) if untied.numel() else math.nan
    return {"loss": loss, "ties": float(tied.float().mean()), "accuracy": accuracy}


def chance_since(rounds: Sequence[int], losses: Sequence[float], chance: float, tolerance: float) -> int | None:
    """The first round from which every logged loss stays within ``tolerance`` of ``chance`` up to the last
    round; None when the last round's is outside (or nothing is logged). NaN rounds (a client excluded) are
    skipped."""
    since = None
    for r, value in zip(rounds, losses, strict=True):
        if math.isnan(value):
            continue
        at_chance = abs(value - chance) <= tolerance
        since = (r if since is None else since) if at_chance else None
    return since


def parameter_digest(params: Mapping[str, torch.Tensor]) -> str:
    """SHA-256 over the names, dtypes, shapes and bytes of ``params``: equal digests = byte-identical encoders."""
    digest = hashlib.sha256()
    for name in sorted(params):
        t = params[name].detach().cpu().contiguous()
        digest.update(f"{name}:{t.dtype}:{tuple(t.shape)}\n".encode())
        digest.update(t.numpy().tobytes())
    return digest.hexdigest()


def encoder_differences(members: Sequence[Mapping[str, torch.Tensor]]) -> list[dict[str, float]]:
    """How different the clients' exported encoders of one seed are, per client i: ``max_abs_diff`` = the largest
    |theta_i - theta_j| over every parameter and every other client j; ``relative_distance`` =
    ||theta_i - mean_j theta_j|| / ||mean_j theta_j|| over the flattened parameters; ``identical`` = how many other
    clients' encoders are byte-identical to i's. One client alone: NaN differences, 0 identical."""
    names = sorted(members[0]) if members else []
    flat = [torch.cat([m[n].detach().reshape(-1).to(torch.float64) for n in names]) for m in members]
    digests = [parameter_digest(m) for m in members]
    mean = torch.stack(flat).mean(0) if flat else torch.zeros(0)
    mean_norm = float(torch.linalg.vector_norm(mean))
    out = []
    for i, theta in enumerate(flat):
        others = [j for j in range(len(flat)) if j != i]
        out.append({
            "max_abs_diff": max((float((theta - flat[j]).abs().max()) for j in others), default=math.nan),
            "relative_distance": (float(torch.linalg.vector_norm(theta - mean)) / mean_norm
                                  if others and mean_norm > 0 else math.nan),
            "identical": float(sum(digests[j] == digests[i] for j in others)),
        })
    return out

