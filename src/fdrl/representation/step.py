"""One training step of a ``ClientStack``: eq 1-8 written once, autograd for the gradients, a masked Adam.

``step_losses`` encodes one step's four state batches with E_theta, evaluates eq 1-5 (``priors.state_losses``)
on z, F_phi on the detached z(s) (the stop-gradient of section 3.4.1) and eq 6-8
(``dynamics.state_action_losses``), for N clients at once ([N, B, D] tensors, one loss per client).
``train_step`` differentiates the clients' summed totals (client i's loss depends only on client i's
parameters, so its gradient is client i's own) and takes one ``masked_adam`` step. It is a pure function
of tensors: eagerly it is the reference (client i in a stack equals client i alone bit for bit), and
``torch.compile`` (``representation.compile``) turns forward, backward and Adam into a few fused C++
loops around the matmuls. Compiled results equal eager ones to float rounding, not bit for bit (inductor
fuses and reorders the arithmetic; ``tests/test_representation_compile.py`` measures the deviation).

Compiled, this step costs about what the former hand-derived gradients did, so they were deleted (issue 15);
eagerly it pays autograd's graph and allocations, as the Flower engine and short runs do (the measurements:
docs/experiments/settings.md, ``benchmarks/representation_throughput.py``).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from fdrl.config import Config, RepresentationSection
from fdrl.errors import ConfigError
from fdrl.nn.stacked import mlp_forward
from fdrl.representation.dynamics import STATE_ACTION_TERMS, state_action_losses
from fdrl.representation.priors import STATE_TERMS, state_losses

LOSS_TERMS = (*STATE_TERMS, "state_total", *STATE_ACTION_TERMS, "state_action_total")
"""Keys of every per-epoch loss dict, in this order."""
_TOTALS = [LOSS_TERMS.index("state_total"), LOSS_TERMS.index("state_action_total")]


def step_losses(encoder: Sequence[torch.Tensor], dynamics: Sequence[torch.Tensor], states: torch.Tensor,
                actions: torch.Tensor, rewards: torch.Tensor, cfg: RepresentationSection) -> torch.Tensor:
    """Every loss term [N, K] (``LOSS_TERMS``) of one step of N clients (eq 1-8).

    ``encoder``/``dynamics``: stacked layers [W_0 [N, out, in], b_0 [N, out], ...]; states [N, 4B, 39] =
    (s_t1, s'_t1, s_t2, s'_t2) standardised, actions [N, 3B, 4] = (a_t1, a_t2, a~_t1), rewards [N, 2B].
    """
    batch = cfg.batch_size
    z1, z1_next, z2, z2_next = mlp_forward(encoder, states).split(batch, dim=1)
    a1, a2, a_wrong = actions.split(batch, dim=1)
    r1, r2 = rewards.split(batch, dim=1)
    losses = state_losses(z1, z1_next, z2, z2_next, a1, a2, r1, r2, cfg)
    z_s, z_target = z1.detach(), z1_next.detach()  # stop-gradient: eq 6-8 train F_phi only
    inputs = torch.cat([torch.cat([z_s, a1], dim=-1), torch.cat([z_s, a_wrong], dim=-1)], dim=1)
    z_pred, z_pred_wrong = mlp_forward(dynamics, inputs).split(batch, dim=1)
    if cfg.dynamics_form == "residual":
        z_pred, z_pred_wrong = z_pred + z_s, z_pred_wrong + z_s
    losses |= state_action_losses(z_s, z_pred, z_pred_wrong, z_target, cfg)
    return torch.stack([losses[k] for k in LOSS_TERMS], dim=1)


def step_gradients(params: Sequence[torch.Tensor], encoder_tensors: int, states: torch.Tensor,
                   actions: torch.Tensor, rewards: torch.Tensor, cfg: RepresentationSection
                   ) -> tuple[list[torch.Tensor], torch.Tensor]:
    """d(L_state + L_SA)/d params of every client, and the losses [N, K]; ``params`` = encoder's then F_phi's.

    Eagerly ``torch.autograd.grad``; under ``torch.compile`` ``torch.func.grad`` (the form dynamo traces).
    """
    def objective(layers: Sequence[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        losses = step_losses(layers[:encoder_tensors], layers[encoder_tensors:], states, actions, rewards, cfg)
        return losses[:, _TOTALS].sum(), losses.detach()

    if torch.compiler.is_compiling():
        grads, losses = torch.func.grad(objective, has_aux=True)(list(params))
        return list(grads), losses
    leaves = [p.detach().requires_grad_() for p in params]
    with torch.enable_grad():
        total, losses = objective(leaves)
        return list(torch.autograd.grad(total, leaves)), losses


# ----------------------------------------------------------------------------- Adam with a row mask


@dataclass
class AdamState:
    """Stacked Adam moments (one [N, ...] tensor per parameter) and per-client step counts (PyTorch's defaults)."""

    exp_avg: list[torch.Tensor]
    exp_avg_sq: list[torch.Tensor]
    steps: np.ndarray  # [N] int64
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8

    @classmethod
    def zeros(cls, params: Sequence[torch.Tensor]) -> AdamState:
        return cls([torch.zeros_like(p) for p in params], [torch.zeros_like(p) for p in params],
                   np.zeros(params[0].shape[0], np.int64))

    def scalars(self, lr: float, active: np.ndarray, device: torch.device | str) -> tuple[torch.Tensor, torch.Tensor]:
        """Count one step for the ``active`` rows of each of S steps (``active`` [S, N], or [N] for one step); their
        lr / (1 - b1^t) and sqrt(1 - b2^t), shaped as ``active``, in one transfer to ``device`` (an epoch's steps
        at once: no host-to-device copy, and so no wait for the device, inside the epoch's loop).

        Computed in float64 on the host from the per-row step counts t, then rounded to float32.
        """
        b1, b2 = self.betas
        active = np.asarray(active, bool)
        counts = self.steps + np.cumsum(active.reshape(-1, active.shape[-1]), axis=0)
        self.steps = counts[-1].copy() if len(counts) else self.steps
        t = np.maximum(counts, 1).astype(np.float64).reshape(active.shape)
        return (torch.tensor(lr / (1.0 - b1 ** t), dtype=torch.float32, device=device),
                torch.tensor(np.sqrt(1.0 - b2 ** t), dtype=torch.float32, device=device))


def masked_adam(params: Sequence[torch.Tensor], grads: Sequence[torch.Tensor], exp_avgs: Sequence[torch.Tensor],
                exp_avg_sqs: Sequence[torch.Tensor], step_size: torch.Tensor, bc2_sqrt: torch.Tensor,
                keep: torch.Tensor, betas: tuple[float, float], eps: float) -> None:
    """One Adam step of stacked tensors [N, ...] in place; rows where ``keep`` [N] is False stay exactly as they are.

    m = b1 m + (1 - b1) g;  v = b2 v + (1 - b2) g^2;  p -= (lr / (1 - b1^t)) m / (sqrt(v) / sqrt(1 - b2^t) + eps),
    with ``step_size`` = lr / (1 - b1^t) and ``bc2_sqrt`` = sqrt(1 - b2^t) per row (``AdamState.scalars``).
    Every operation is elementwise, so a row's result does not depend on the other rows.
    """
    b1, b2 = betas
    for p, g, m, v in zip(params, grads, exp_avgs, exp_avg_sqs, strict=True):
        shape = (-1,) + (1,) * (p.dim() - 1)
        row_keep, size, bc2 = keep.view(shape), step_size.view(shape), bc2_sqrt.view(shape)
        new_m = m * b1 + g * (1.0 - b1)
        new_v = v * b2 + (g * g) * (1.0 - b2)
        new_p = p - (new_m / (new_v.sqrt() / bc2 + eps)) * size
        p.copy_(torch.where(row_keep, new_p, p))
        m.copy_(torch.where(row_keep, new_m, m))
        v.copy_(torch.where(row_keep, new_v, v))


def train_step(params: list[torch.Tensor], exp_avgs: list[torch.Tensor], exp_avg_sqs: list[torch.Tensor],
               step_size: torch.Tensor, bc2_sqrt: torch.Tensor, keep: torch.Tensor, tables: tuple[torch.Tensor, ...],
               indices: tuple[torch.Tensor, ...], encoder_tensors: int, cfg: RepresentationSection,
               betas: tuple[float, float], eps: float) -> torch.Tensor:
    """One step of N clients: updates ``params`` and the moments in place; returns the losses [N, K].

    ``tables`` = (states [2T, 39], actions [T, 4], rewards [T]) of all clients and ``indices`` this
    step's rows into them ([N, 4B], [N, 3B], [N, 2B], as ``ClientStack._epoch_indices``).
    """
    n = params[0].shape[0]
    states, actions, rewards = (t[i.reshape(-1)].view(n, i.shape[1], *t.shape[1:])
                                for t, i in zip(tables, indices, strict=True))
    grads, losses = step_gradients(params, encoder_tensors, states, actions, rewards, cfg)
    masked_adam(params, grads, exp_avgs, exp_avg_sqs, step_size, bc2_sqrt, keep, betas, eps)
    return losses


_COMPILED: Callable[..., torch.Tensor] | None = None


def compiled_train_step() -> Callable[..., torch.Tensor]:
    """``train_step`` under ``torch.compile`` (inductor, static shapes; compiled on first call per shape)."""
    global _COMPILED
    if _COMPILED is None:
        _COMPILED = torch.compile(train_step, dynamic=False, fullgraph=True)
    return _COMPILED


def use_compiled_step(config: Config, engine: str, train_rows: Sequence[int] = ()) -> bool:
    """``representation.compile`` for one stack: on, off, or (auto) on for a big enough embedded run.

    auto compiles when the stack's planned optimiser steps, rounds x local epochs x the largest
    client's minibatches per epoch (``train_rows``: training-split sizes), reach
    ``representation.compile_min_steps``. A Flower client compiles only with ``on``: a process per
    message (deployment) would pay the compile in every round. Without a C++ compiler auto stays eager
    and on raises ``ConfigError``.
    """
    mode, rep = config.representation.compile, config.representation
    if mode == "off":
        return False
    if not has_cpp_compiler():
        if mode == "on":
            raise ConfigError("representation.compile=on needs a C++ compiler for torch.compile (g++ or clang++, "
                              "or CXX set); install one or set representation.compile=off")
        return False
    if mode == "on":
        return True
    return engine == "embedded" and planned_steps(config, train_rows) >= rep.compile_min_steps


def planned_steps(config: Config, train_rows: Sequence[int]) -> int:
    """Optimiser steps of one stack in the whole run: rounds x local epochs x the largest client's minibatches."""
    rep = config.representation
    return config.federation.rounds * rep.local_epochs * (max(train_rows, default=0) // rep.batch_size)


def has_cpp_compiler() -> bool:
    """Whether inductor can find a C++ compiler (``$CXX``, g++, clang++ or c++ on the PATH)."""
    return any(shutil.which(c) for c in (os.environ.get("CXX", ""), "g++", "clang++", "c++") if c)
