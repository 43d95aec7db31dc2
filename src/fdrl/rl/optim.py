"""Adam (Kingma & Ba 2015) over a fixed list of tensors: one fused kernel per step, gradients passed in.

The update is ``torch.optim.Adam(fused=True)``'s (the same ``_fused_adam_`` kernel, so the same numbers)
without the optimiser framework around it (param groups, hooks, per-step state checks), which cost as
much CPU time as the kernel itself for one agent's 155k critic parameters (benchmarks/td3_throughput.py).
The checkpoint keys are ``torch.optim.Adam``'s: ``<i>.exp_avg``, ``<i>.exp_avg_sq``, ``<i>.step``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch
from torch.autograd.graph import increment_version


class Adam:
    """Adam with bias correction, no weight decay; ``step(grads)`` updates ``params`` in place."""

    def __init__(self, params: Iterable[torch.Tensor], lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.params = [p for p in params]
        self.lr, self.betas, self.eps = lr, betas, eps
        self.exp_avgs = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.exp_avg_sqs = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        # one step counter per tensor, as the fused kernel reads them (all equal: every tensor steps together)
        self.steps = [torch.zeros((), dtype=torch.float32, device=p.device) for p in self.params]

    @torch.no_grad()
    def step(self, grads: Sequence[torch.Tensor]) -> None:
        """theta <- theta - lr m_hat / (sqrt(v_hat) + eps) with this step's ``grads`` (one per parameter)."""
        torch._foreach_add_(self.steps, 1.0)
        # the fused kernel pairs elements by memory position (it copies a non-contiguous parameter, not its
        # gradient): every tensor goes in as a contiguous view in its parameter's memory order (a transposed
        # weight, fdrl.nn.stacked, then costs no copy), a gradient laid out otherwise is copied into that order
        orders = [None if p.is_contiguous() else _memory_order(p) for p in self.params]
        params, exp_avgs, exp_avg_sqs, grads = (
            [t if o is None else t.permute(o) for t, o in zip(ts, orders, strict=True)]
            for ts in (self.params, self.exp_avgs, self.exp_avg_sqs, grads))
        grads = [g.contiguous() for g in grads]
        torch._fused_adam_(params, grads, exp_avgs, exp_avg_sqs, [], self.steps, lr=self.lr,
                           beta1=self.betas[0], beta2=self.betas[1], weight_decay=0.0, eps=self.eps, amsgrad=False,
                           maximize=False)
        # the fused kernel does not mark its in-place writes (the bf16 weight cache of fdrl.nn.stacked reads them)
        increment_version(self.params)

    def state_dict(self) -> dict[str, torch.Tensor]:
        state = {}
        for i, (m, v, s) in enumerate(zip(self.exp_avgs, self.exp_avg_sqs, self.steps, strict=True)):
            state.update({f"{i}.exp_avg": m, f"{i}.exp_avg_sq": v, f"{i}.step": s})
        return state

    @torch.no_grad()
    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore ``state_dict``'s tensors; a tensor without saved moments (never stepped) keeps zeros."""
        for i, (m, v, s) in enumerate(zip(self.exp_avgs, self.exp_avg_sqs, self.steps, strict=True)):
            if f"{i}.step" in state:
                m.copy_(state[f"{i}.exp_avg"])
                v.copy_(state[f"{i}.exp_avg_sq"])
                s.copy_(state[f"{i}.step"].reshape(()))


def _memory_order(t: torch.Tensor) -> list[int]:
    """The permutation of ``t``'s dims that lists them from the largest stride down (identity if contiguous)."""
    return sorted(range(t.dim()), key=lambda d: -t.stride(d))
