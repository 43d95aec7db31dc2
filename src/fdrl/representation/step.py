"""One training step of a ``ClientStack``: eq 1-8 from the representation object, autograd, a masked Adam.

``step_gradients`` differentiates the clients' summed totals of ``StackedRepresentation.losses`` (client i's loss
depends only on client i's parameters, so its gradient is client i's own) with respect to explicitly passed
parameter tensors; ``client_stack_step`` takes one ``masked_adam`` step and moves the EMA target encoder
(``representation.dynamics_target = ema``). It is a pure function of tensors: eagerly it is the reference (client
i in a stack equals client i alone bit for bit), and ``torch.compile`` (``representation.compile``) turns
forward, backward and Adam into a few fused C++ loops around the matmuls. Compiled results equal eager ones to
float rounding, not bit for bit (inductor fuses and reorders the arithmetic;
``tests/test_representation_compile.py`` measures the deviation).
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
from fdrl.representation.model import LOSS_TERMS, LossBatch, StackedRepresentation

_TOTALS = [LOSS_TERMS.index("state_total"), LOSS_TERMS.index("state_action_total")]


def step_gradients(representation: StackedRepresentation, params: Sequence[torch.Tensor], batch: LossBatch,
                   cfg: RepresentationSection, target: Sequence[torch.Tensor] = ()
                   ) -> tuple[list[torch.Tensor], torch.Tensor]:
    """d(L_state + L_SA)/d params of every client, and the losses [N, K] (``LOSS_TERMS``).

    ``params`` = E_theta's then F_phi's tensors; ``target`` the EMA target encoder's (empty: none).
    Eagerly ``torch.autograd.grad``; under ``torch.compile`` ``torch.func.grad`` (the form dynamo traces).
    """
    def objective(layers: Sequence[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        terms = representation.losses(batch, cfg, layers, list(target) or None)
        losses = torch.stack([terms[k] for k in LOSS_TERMS], dim=1)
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


def ema_update(target: Sequence[torch.Tensor], online: Sequence[torch.Tensor], tau: float, keep: torch.Tensor
               ) -> None:
    """target <- target + tau (online - target) in place for the rows where ``keep`` [N] is True (``torch.lerp``)."""
    for t, p in zip(target, online, strict=True):
        t.copy_(torch.where(keep.view((-1,) + (1,) * (t.dim() - 1)), torch.lerp(t, p, tau), t))


def client_stack_step(representation: StackedRepresentation, params: list[torch.Tensor], target: list[torch.Tensor],
                      exp_avgs: list[torch.Tensor], exp_avg_sqs: list[torch.Tensor], step_size: torch.Tensor,
                      bc2_sqrt: torch.Tensor, keep: torch.Tensor, tables: tuple[torch.Tensor, ...],
                      indices: tuple[torch.Tensor, ...], cfg: RepresentationSection, betas: tuple[float, float],
                      eps: float) -> torch.Tensor:
    """One step of N clients: updates ``params``, the moments and ``target`` in place; returns the losses [N, K].

    ``tables`` = (raw states [2T, 39], actions [T, 4], rewards [T]) of all clients and ``indices`` this
    step's rows into them ([N, 4B], [N, (2 + W) B], [N, 2B], as ``ClientStack._epoch_indices``).
    """
    n = params[0].shape[0]
    batch = LossBatch(*(t[i.reshape(-1)].view(n, i.shape[1], *t.shape[1:]) for t, i in zip(tables, indices,
                                                                                              strict=True)))
    grads, losses = step_gradients(representation, params, batch, cfg, target)
    masked_adam(params, grads, exp_avgs, exp_avg_sqs, step_size, bc2_sqrt, keep, betas, eps)
    if target:
        ema_update(target, params[:len(target)], cfg.target_ema_tau, keep)
    return losses


_COMPILED: Callable[..., torch.Tensor] | None = None


def compiled_client_stack_step() -> Callable[..., torch.Tensor]:
    """``client_stack_step`` under ``torch.compile`` (inductor, static shapes; compiled on first call per shape)."""
    global _COMPILED
    if _COMPILED is None:
        _COMPILED = torch.compile(client_stack_step, dynamic=False, fullgraph=True)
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
