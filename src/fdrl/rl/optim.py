"""Adam (Kingma & Ba 2015) over a fixed list of tensors, stepped with gradients passed in.

A thin layer over ``torch.optim.Adam(fused=True)``, public API only: ``step(grads)`` hands this step's
gradients to the optimiser (``.grad``), steps it and drops them, so the callers never keep ``.grad``
around between updates. The checkpoint keys are ``torch.optim.Adam``'s per-parameter state flattened:
``<i>.exp_avg``, ``<i>.exp_avg_sq``, ``<i>.step`` (the keys of earlier fdrl checkpoints too).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch
from torch.autograd.graph import increment_version

KEYS = ("exp_avg", "exp_avg_sq", "step")


def in_param_strides(params: Sequence[torch.Tensor], grads: Sequence[torch.Tensor]) -> list[torch.Tensor]:
    """``grads`` laid out as their parameters: the fused kernel pairs parameter and gradient elements by memory
    position, so a gradient laid out otherwise (``fdrl.nn.stacked`` keeps weights as transposed views) is copied
    into its parameter's strides."""
    return [g if g.stride() == p.stride() else torch.empty_like(p).copy_(g) for p, g in zip(params, grads, strict=True)]


class Adam:
    """Adam with bias correction, no weight decay; ``step(grads)`` updates ``params`` in place."""

    def __init__(self, params: Iterable[torch.Tensor], lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.params = [p for p in params]
        self.optimizer = torch.optim.Adam(self.params, lr=lr, betas=betas, eps=eps, fused=True)
        # every tensor's state exists from the start (zeros, step 0: what Adam's first step creates), so a
        # checkpoint written before the first step holds every key
        self._load({i: {"exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                        "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format),
                        "step": torch.zeros((), dtype=torch.float32, device=p.device)}
                    for i, p in enumerate(self.params)})

    @property
    def lr(self) -> float:
        return self.optimizer.param_groups[0]["lr"]

    @lr.setter
    def lr(self, value: float) -> None:
        self.optimizer.param_groups[0]["lr"] = value

    @property
    def exp_avgs(self) -> list[torch.Tensor]:
        """First moments, one per parameter (``steps``, ``exp_avg_sqs``: step counters, second moments)."""
        return self._state("exp_avg")

    @property
    def exp_avg_sqs(self) -> list[torch.Tensor]:
        return self._state("exp_avg_sq")

    @property
    def steps(self) -> list[torch.Tensor]:
        return self._state("step")

    def _state(self, key: str) -> list[torch.Tensor]:
        return [self.optimizer.state[p][key] for p in self.params]

    @torch.no_grad()
    def step(self, grads: Sequence[torch.Tensor]) -> None:
        """theta <- theta - lr m_hat / (sqrt(v_hat) + eps) with this step's ``grads`` (one per parameter)."""
        for p, g in zip(self.params, in_param_strides(self.params, grads), strict=True):
            p.grad = g
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        # the fused kernel does not mark its in-place writes; fdrl.nn.stacked's bf16 cache tells a change by them
        increment_version(self.params)

    def state_dict(self) -> dict[str, torch.Tensor]:
        state = self.optimizer.state_dict()["state"]
        return {f"{i}.{k}": state[i][k] for i in range(len(self.params)) for k in KEYS}

    @torch.no_grad()
    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore ``state_dict``'s tensors (copies); a tensor without saved moments (never stepped) keeps zeros."""
        current = self.optimizer.state_dict()["state"]
        restored = {}
        for i in range(len(self.params)):
            if f"{i}.step" in state:
                restored[i] = {"exp_avg": state[f"{i}.exp_avg"].clone(), "exp_avg_sq": state[f"{i}.exp_avg_sq"].clone(),
                               "step": state[f"{i}.step"].reshape(()).clone()}
            else:
                restored[i] = current[i]
        self._load(restored)

    def _load(self, per_param: dict[int, dict[str, torch.Tensor]]) -> None:
        self.optimizer.load_state_dict({"state": per_param,
                                        "param_groups": self.optimizer.state_dict()["param_groups"]})
        # moments in their parameter's strides: the fused kernel pairs elements by memory position, and a
        # checkpoint's tensors come back contiguous while fdrl.nn.stacked's weights are transposed views
        for param in self.params:
            state = self.optimizer.state[param]
            for key in ("exp_avg", "exp_avg_sq"):
                if state[key].stride() != param.stride():
                    state[key] = torch.empty_like(param).copy_(state[key])
