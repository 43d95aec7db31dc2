"""One training step of a ``ClientStack`` as one function: the form ``representation.compile`` compiles.

``objective_and_output_grads`` is the part both step forms share: the split of one step's batches,
eq 1-5 on z (``fused.state_losses_and_grads``), F_phi on the detached z(s) (stop-gradient), eq 6-8
(``fused.state_action_losses_and_grads``). The eager step (``ClientStack._losses_and_grads`` then
``stacked.adam_step``) runs it with preallocated buffers; ``train_step`` runs the whole step -- gather,
forward, hand-derived gradients, backward, Adam -- as one pure function of tensors, which
``torch.compile`` (inductor) turns into a few fused C++ loops around the matmuls: a paper-sized round
ran 1.39x faster than eager on a quiet box (7 clients, real data, ``benchmarks/pretrain_speed.py``).
Compiled results equal eager ones to float rounding, not bit for bit (inductor fuses and reorders the
elementwise and reduction arithmetic; ``tests/test_representation_compile.py`` measures the deviation).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Sequence

import torch

from fdrl.config import Config, RepresentationSection
from fdrl.errors import ConfigError
from fdrl.representation.dynamics import STATE_ACTION_TERMS, state_action_losses
from fdrl.representation.fused import state_action_losses_and_grads, state_losses_and_grads
from fdrl.representation.priors import STATE_TERMS, state_losses
from fdrl.representation.stacked import ParamTable, adam_update, mlp_backward, mlp_forward

LOSS_TERMS = (*STATE_TERMS, "state_total", *STATE_ACTION_TERMS, "state_action_total")
"""Keys of every per-epoch loss dict, in this order."""

Predict = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
"""(z1, a1, a_wrong) -> F_phi's MLP output for [z1, a1] then [z1, a_wrong], [N, 2B, D]."""


def objective_and_output_grads(z: torch.Tensor, predict: Predict, actions: torch.Tensor, rewards: torch.Tensor,
                               cfg: RepresentationSection
                               ) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    """Every loss term [N] of one step (eq 1-8), d L_state / d z [N, 4B, D] and d L_SA / d F-output [N, 2B, D].

    z = E_theta(s_t1, s'_t1, s_t2, s'_t2) [N, 4B, D], actions [N, 3B, 4] = (a_t1, a_t2, a~_t1), rewards
    [N, 2B] = (r_t1, r_t2). F_phi sees z(s) and z(s') as constants, so eq 6-8 never reach theta.
    """
    batch = cfg.batch_size
    z1, z1_next, z2, z2_next = z.split(batch, dim=1)
    a1, a2, a_wrong = actions.split(batch, dim=1)
    r1, r2 = rewards.split(batch, dim=1)
    losses, grad_z = state_losses_and_grads(z1, z1_next, z2, z2_next, a1, a2, r1, r2, cfg)
    z_pred, z_pred_wrong = predict(z1, a1, a_wrong).split(batch, dim=1)
    if cfg.dynamics_form == "residual":
        z_pred, z_pred_wrong = z_pred + z1, z_pred_wrong + z1
    sa_losses, grad_out = state_action_losses_and_grads(z_pred, z_pred_wrong, z1_next, cfg)
    return losses | sa_losses, torch.cat(grad_z, dim=1), torch.cat(grad_out, dim=1)


def train_step(params: torch.Tensor, exp_avg: torch.Tensor, exp_avg_sq: torch.Tensor, step_size: torch.Tensor,
               bc2_sqrt: torch.Tensor, keep: torch.Tensor, tables: tuple[torch.Tensor, ...],
               indices: tuple[torch.Tensor, ...], table: ParamTable, cfg: RepresentationSection,
               betas: tuple[float, float], eps: float) -> torch.Tensor:
    """One step of N clients; updates ``params``, ``exp_avg``, ``exp_avg_sq`` [N, P] in place; losses [N, K].

    ``tables`` = (states [2T, 39], actions [T, 4], rewards [T]) of all clients and ``indices`` this
    step's rows into them ([N, 4B], [N, 3B], [N, 2B], as ``ClientStack._epoch_indices``); ``step_size``,
    ``bc2_sqrt`` [N, 1] from ``stacked.adam_scalars``; rows where ``keep`` [N, 1] is False stay as they are.
    """
    n = params.shape[0]
    states, actions, rewards = (t[i.reshape(-1)].view(n, i.shape[1], *t.shape[1:])
                                for t, i in zip(tables, indices, strict=True))
    encoder, dynamics = table.views(params, "encoder"), table.views(params, "dynamics")
    encoded = mlp_forward(encoder, states)
    inputs: list[torch.Tensor] = []

    def predict(z1: torch.Tensor, a1: torch.Tensor, a_wrong: torch.Tensor) -> torch.Tensor:
        inputs.append(torch.cat([torch.cat([z1, a1], dim=-1), torch.cat([z1, a_wrong], dim=-1)], dim=1))
        predicted.extend(mlp_forward(dynamics, inputs[0]))
        return predicted[-1]

    predicted: list[torch.Tensor] = []
    losses, grad_z, grad_pred = objective_and_output_grads(encoded[-1], predict, actions, rewards, cfg)
    grads = (mlp_backward(encoder, states, encoded, grad_z)
             + mlp_backward(dynamics, inputs[0], predicted, grad_pred))
    grad = torch.cat([g.reshape(n, -1) for g in grads], dim=1)
    new_params, new_avg, new_avg_sq = adam_update(params, grad, exp_avg, exp_avg_sq, step_size, bc2_sqrt, betas, eps)
    params.copy_(torch.where(keep, new_params, params))
    exp_avg.copy_(torch.where(keep, new_avg, exp_avg))
    exp_avg_sq.copy_(torch.where(keep, new_avg_sq, exp_avg_sq))
    return torch.stack([losses[k] for k in LOSS_TERMS], dim=1)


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


# ----------------------------------------------------------------------------- autograd (prototype for the benchmark)

def stacked_mlp(layers: Sequence[torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """A stacked Linear/ReLU MLP: ``layers`` = [W_0 [N, out, in], b_0 [N, out], ...], x [N, rows, in]."""
    count = len(layers) // 2
    for k in range(count):
        x = torch.baddbmm(layers[2 * k + 1].unsqueeze(1), x, layers[2 * k].transpose(1, 2))
        if k < count - 1:
            x = torch.relu(x)
    return x


def step_losses(encoder: Sequence[torch.Tensor], dynamics: Sequence[torch.Tensor], states: torch.Tensor,
                actions: torch.Tensor, rewards: torch.Tensor, cfg: RepresentationSection) -> torch.Tensor:
    """Every loss term [N, K] (``LOSS_TERMS``) of one step of N clients: eq 1-5 on z, eq 6-8 on F_phi(z.detach())."""
    batch = cfg.batch_size
    z1, z1_next, z2, z2_next = stacked_mlp(encoder, states).split(batch, dim=1)
    a1, a2, a_wrong = actions.split(batch, dim=1)
    r1, r2 = rewards.split(batch, dim=1)
    losses = state_losses(z1, z1_next, z2, z2_next, a1, a2, r1, r2, cfg)
    z_s, z_target = z1.detach(), z1_next.detach()  # stop-gradient of section 3.4.1
    inputs = torch.cat([torch.cat([z_s, a1], dim=-1), torch.cat([z_s, a_wrong], dim=-1)], dim=1)
    z_pred, z_pred_wrong = stacked_mlp(dynamics, inputs).split(batch, dim=1)
    if cfg.dynamics_form == "residual":
        z_pred, z_pred_wrong = z_pred + z_s, z_pred_wrong + z_s
    losses |= state_action_losses(z_pred, z_pred_wrong, z_target, cfg)
    return torch.stack([losses[k] for k in LOSS_TERMS], dim=1)


_USE_FUNC_GRAD = False
_TOTALS = [LOSS_TERMS.index("state_total"), LOSS_TERMS.index("state_action_total")]


def autograd_train_step(params: torch.Tensor, exp_avg: torch.Tensor, exp_avg_sq: torch.Tensor,
                        step_size: torch.Tensor, bc2_sqrt: torch.Tensor, keep: torch.Tensor,
                        tables: tuple[torch.Tensor, ...], indices: tuple[torch.Tensor, ...], table: ParamTable,
                        cfg: RepresentationSection, betas: tuple[float, float], eps: float) -> torch.Tensor:
    """``train_step`` with autograd (``torch.func.grad``) on ``step_losses`` instead of hand-derived gradients."""
    n = params.shape[0]
    states, actions, rewards = (t[i.reshape(-1)].view(n, i.shape[1], *t.shape[1:])
                                for t, i in zip(tables, indices, strict=True))
    count = len(table.views(params, "encoder"))

    def objective(layers: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        losses = step_losses(layers[:count], layers[count:], states, actions, rewards, cfg)
        return losses[:, _TOTALS].sum(), losses.detach()

    leaves = table.views(params, "encoder") + table.views(params, "dynamics")
    if torch.compiler.is_compiling() or _USE_FUNC_GRAD:
        grads, losses = torch.func.grad(objective, has_aux=True)(leaves)
    else:
        leaves = [p.detach().requires_grad_() for p in leaves]
        with torch.enable_grad():
            total, losses = objective(leaves)
            grads = torch.autograd.grad(total, leaves)
    grad = torch.cat([g.reshape(n, -1) for g in grads], dim=1)
    new_params, new_avg, new_avg_sq = adam_update(params, grad, exp_avg, exp_avg_sq, step_size, bc2_sqrt, betas, eps)
    params.copy_(torch.where(keep, new_params, params))
    exp_avg.copy_(torch.where(keep, new_avg, exp_avg))
    exp_avg_sq.copy_(torch.where(keep, new_avg_sq, exp_avg_sq))
    return losses


_COMPILED_AUTOGRAD: Callable[..., torch.Tensor] | None = None


def compiled_autograd_train_step() -> Callable[..., torch.Tensor]:
    global _COMPILED_AUTOGRAD
    if _COMPILED_AUTOGRAD is None:
        _COMPILED_AUTOGRAD = torch.compile(autograd_train_step, dynamic=False, fullgraph=True)
    return _COMPILED_AUTOGRAD
