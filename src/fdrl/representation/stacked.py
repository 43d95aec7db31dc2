"""N clients' networks as one stacked tensor: a flat parameter table [N, P], batched MLPs, masked Adam.

Client i is row i of every tensor, and no operation mixes rows, so a client's numbers do not depend on
which other clients share its stack (a test checks this bit for bit). Layers run as ``torch.baddbmm``
over the stack; Adam is written out elementwise so that one client can skip a step (``mask``) without
touching the others, e.g. when its dataset has fewer minibatches per epoch than the largest one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn


@dataclass(frozen=True)
class Slot:
    """Where one named parameter sits in a row of the flat table."""

    name: str
    shape: tuple[int, ...]
    offset: int

    @property
    def size(self) -> int:
        return math.prod(self.shape)


class ParamTable:
    """The named parameters of some modules laid out one after another in a flat row of length ``size``."""

    def __init__(self, modules: dict[str, nn.Module]):
        self.slots: list[Slot] = []
        offset = 0
        for prefix, module in modules.items():
            for name, p in module.named_parameters():
                self.slots.append(Slot(f"{prefix}.{name}", tuple(p.shape), offset))
                offset += p.numel()
        self.size = offset
        self.by_name = {s.name: s for s in self.slots}

    def flatten(self, modules: dict[str, nn.Module]) -> torch.Tensor:
        """One row [P] holding the modules' parameters in slot order."""
        named = {f"{prefix}.{n}": p for prefix, m in modules.items() for n, p in m.named_parameters()}
        return torch.cat([named[s.name].detach().reshape(-1) for s in self.slots])

    def views(self, flat: torch.Tensor, prefix: str) -> list[torch.Tensor]:
        """[N, *shape] views into ``flat`` [N, P] of every slot under ``prefix`` (weight, bias, weight, ...)."""
        n = flat.shape[0]
        return [flat[:, s.offset:s.offset + s.size].view(n, *s.shape) for s in self.slots
                if s.name.startswith(prefix + ".")]


def mlp_forward(layers: list[torch.Tensor], x: torch.Tensor, outputs: list[torch.Tensor] | None = None
                ) -> list[torch.Tensor]:
    """Every layer's output of a stacked Linear/ReLU MLP (the last one is the MLP's output).

    Layer k computes ``baddbmm(b_k, x, W_k^T)`` then ReLU (not on the last layer); ``layers`` is
    [W_0, b_0, W_1, b_1, ...] with W_k [N, out, in], b_k [N, out]. ``outputs``: buffers to write into
    (allocated when None).
    """
    count = len(layers) // 2
    result = []
    for k in range(count):
        weight, bias = layers[2 * k], layers[2 * k + 1]
        out = torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2), out=None if outputs is None else outputs[k])
        if k < count - 1:
            out.relu_()
        result.append(out)
        x = out
    return result


def mlp_backward(layers: list[torch.Tensor], x: torch.Tensor, outputs: list[torch.Tensor], grad_out: torch.Tensor,
                 grads: list[torch.Tensor] | None = None, inputs_grad: list[torch.Tensor] | None = None
                 ) -> list[torch.Tensor]:
    """d loss / d (W_0, b_0, W_1, ...) given d loss / d output [N, rows, out]: the backward autograd would run.

    ``x`` and ``outputs`` are the input and ``mlp_forward``'s outputs; ``grads`` (copied into) and
    ``inputs_grad`` (per hidden layer) are buffers, allocated when None.
    """
    result: list[torch.Tensor] = [grad_out] * len(layers)
    g = grad_out
    for k in range(len(outputs) - 1, -1, -1):
        inp = x if k == 0 else outputs[k - 1]
        weight_grad = torch.bmm(g.transpose(1, 2), inp)
        if grads is None:
            result[2 * k], result[2 * k + 1] = weight_grad, torch.sum(g, dim=1)
        else:
            result[2 * k] = grads[2 * k].copy_(weight_grad)
            result[2 * k + 1] = torch.sum(g, dim=1, out=grads[2 * k + 1])
        if k > 0:
            g = torch.bmm(g, layers[2 * k], out=None if inputs_grad is None else inputs_grad[k - 1])
            # ReLU': autograd's own kernel (0 where the ReLU output is 0), in place
            torch.ops.aten.threshold_backward.grad_input(g, outputs[k - 1], 0.0, grad_input=g)
    return result


class StackedMLP:
    """``mlp_forward``/``mlp_backward`` of a stacked MLP in preallocated buffers (the eager step).

    The backward is the one autograd would run, without the graph and with no allocation per step:
    the activations of one step stay in the same (cache-warm) memory from step to step.
    """

    def __init__(self, layers: list[torch.Tensor], grads: list[torch.Tensor], rows: int):
        self.layers, self.grads = layers, grads  # weights/biases [N, ...] and their gradient buffers
        n = layers[0].shape[0]
        self.outputs = [torch.empty(n, rows, w.shape[1], device=w.device) for w in layers[0::2]]
        self.inputs_grad = [torch.empty(n, rows, w.shape[2], device=w.device) for w in layers[2::2]]
        self.x: torch.Tensor | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The output [N, rows, out]; keeps what backward needs."""
        self.x = x
        return mlp_forward(self.layers, x, self.outputs)[-1]

    def backward(self, grad_out: torch.Tensor) -> None:
        """Write d loss / d (W, b) of every layer into ``grads``, given d loss / d output [N, rows, out]."""
        mlp_backward(self.layers, self.x, self.outputs, grad_out, self.grads, self.inputs_grad)


@dataclass
class AdamState:
    """Stacked Adam moments [N, P] and per-client step counts (Kingma & Ba 2015, PyTorch's defaults)."""

    exp_avg: torch.Tensor
    exp_avg_sq: torch.Tensor
    steps: np.ndarray  # [N] int64
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8

    @classmethod
    def zeros(cls, n: int, size: int, device: str | torch.device = "cpu") -> AdamState:
        return cls(torch.zeros(n, size, device=device), torch.zeros(n, size, device=device), np.zeros(n, np.int64))


def adam_scalars(state: AdamState, lr: float, active: np.ndarray, device: torch.device | str
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Count one step for the ``active`` rows; their step size lr / (1 - b1^t) and sqrt(1 - b2^t), [N, 1] each.

    Computed in float64 on the host from the per-row step counts t, then rounded to float32.
    """
    b1, b2 = state.betas
    state.steps = state.steps + active
    t = np.maximum(state.steps, 1).astype(np.float64)
    step_size = torch.tensor(lr / (1.0 - b1 ** t), dtype=torch.float32, device=device).unsqueeze(1)
    bc2_sqrt = torch.tensor(np.sqrt(1.0 - b2 ** t), dtype=torch.float32, device=device).unsqueeze(1)
    return step_size, bc2_sqrt


def adam_update(params: torch.Tensor, grad: torch.Tensor, exp_avg: torch.Tensor, exp_avg_sq: torch.Tensor,
                step_size: torch.Tensor, bc2_sqrt: torch.Tensor, betas: tuple[float, float], eps: float
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Adam's new (params, exp_avg, exp_avg_sq) as new tensors, every operation elementwise."""
    b1, b2 = betas
    exp_avg = exp_avg * b1 + grad * (1.0 - b1)
    exp_avg_sq = exp_avg_sq * b2 + (grad * grad) * (1.0 - b2)
    return params - (exp_avg / (exp_avg_sq.sqrt() / bc2_sqrt + eps)) * step_size, exp_avg, exp_avg_sq


def adam_step(params: torch.Tensor, grad: torch.Tensor, state: AdamState, lr: float,
              mask: np.ndarray | None = None) -> None:
    """One Adam update of ``params`` [N, P] in place; rows where ``mask`` is False stay exactly as they are.

    m = b1 m + (1 - b1) g;  v = b2 v + (1 - b2) g^2;  p -= (lr / (1 - b1^t)) m / (sqrt(v) / sqrt(1 - b2^t) + eps).
    Every operation is elementwise (no fused multiply-add), so a row's result is independent of the stack.
    """
    b1, b2 = state.betas
    active = np.ones(len(state.steps), bool) if mask is None else np.asarray(mask, bool)
    step_size, bc2_sqrt = adam_scalars(state, lr, active, params.device)
    if active.all():  # the same operations as adam_update, in place
        state.exp_avg.mul_(b1).add_(grad * (1.0 - b1))
        state.exp_avg_sq.mul_(b2).add_((grad * grad).mul_(1.0 - b2))
        denom = state.exp_avg_sq.sqrt().div_(bc2_sqrt).add_(state.eps)
        params.sub_(torch.div(state.exp_avg, denom, out=denom).mul_(step_size))
        return
    new_params, exp_avg, exp_avg_sq = adam_update(params, grad, state.exp_avg, state.exp_avg_sq, step_size,
                                                  bc2_sqrt, state.betas, state.eps)
    keep = torch.as_tensor(active, device=params.device).unsqueeze(1)
    state.exp_avg = torch.where(keep, exp_avg, state.exp_avg)
    state.exp_avg_sq = torch.where(keep, exp_avg_sq, state.exp_avg_sq)
    params.copy_(torch.where(keep, new_params, params))
