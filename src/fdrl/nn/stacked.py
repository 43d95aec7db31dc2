"""N independent MLPs as one stack of parameters: the one network module of the representation and RL stages.

Member k's weights are slice ``[k]`` of every parameter, in ``nn.Linear``'s layout (weight ``[N, out, in]``,
bias ``[N, out]``), so ``x [N, B, in] -> y [N, B, out]`` is one ``torch.baddbmm`` per layer for all members,
and no operation mixes members: member k's numbers do not depend on which members share its stack. The
layers sit in an ``nn.Sequential`` with a ReLU between them (``net.0``, ``net.2``, ...), so a member's
parameters carry the names of ``representation.networks.mlp`` (``net.0.weight``, ``net.4.bias``).

``compute_dtype`` (``torch.bfloat16`` for ``rl.precision = bf16``): the module keeps a copy of its weights in
that dtype, recast only after a parameter changed in place (its version counter: optimiser steps, Polyak);
``gradients`` differentiates through the copies and casts back. Under bf16 autocast every matmul would
otherwise cast its fp32 weights again, a large share of a critic update (docs/experiments/settings.md).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn


def mlp_forward(layers: Sequence[torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """A stacked Linear/ReLU MLP's last pre-activation: ``layers`` = [W_0 [N, out, in], b_0 [N, out], W_1, ...]."""
    count = len(layers) // 2
    for k in range(count):
        x = torch.baddbmm(layers[2 * k + 1].unsqueeze(1), x, layers[2 * k].transpose(1, 2))
        if k < count - 1:
            x = x.relu_()  # in place on the fresh matmul output (baddbmm's backward does not need it)
    return x


class StackedLinear(nn.Module):
    """N linear layers ``y_k = x_k W_k^T + b_k``; weight ``[N, out, in]``, bias ``[N, out]``.

    The weight is stored in memory as ``[N, in, out]`` (it is that tensor's transpose view), so the matmul
    operand ``W^T`` is contiguous and autograd's gradient ``x^T g`` comes out in the weight's own strides (an
    optimiser then walks parameter and gradient in the same memory order, without a copy).
    """

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor) -> None:
        super().__init__()
        self.weight = nn.Parameter(weight.detach().transpose(1, 2).contiguous().transpose(1, 2))
        self.bias = nn.Parameter(bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias.unsqueeze(1), x, self.weight.transpose(1, 2))


class StackedMLP(nn.Module):
    """N MLPs ``sizes[0] -> ... -> sizes[-1]`` with ReLU between layers and an optional tanh output.

    ``forward(x, params)`` may be given other tensors in place of the parameters (``[W_0, b_0, W_1, ...]``,
    the order of ``parameters()``), e.g. a slice of the members.
    """

    def __init__(self, weights: Sequence[tuple[torch.Tensor, torch.Tensor]], output: str = "linear",
                 compute_dtype: torch.dtype | None = None) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for k, (weight, bias) in enumerate(weights):
            layers += [StackedLinear(weight, bias)] + ([nn.ReLU()] if k < len(weights) - 1 else [])
        self.net = nn.Sequential(*layers)
        self.output = output
        self.compute_dtype = compute_dtype
        self._cache: tuple[list[torch.Tensor], list[torch.Tensor], list[int]] | None = None

    @classmethod
    def seeded(cls, generators: Sequence[torch.Generator], sizes: Sequence[int], output: str = "linear",
               compute_dtype: torch.dtype | None = None) -> StackedMLP:
        """Member k drawn from ``generators[k]`` with ``nn.Linear``'s default bounds (U(+-1/sqrt(in)))."""
        def uniform(shape: tuple[int, ...], bound: float) -> torch.Tensor:
            return torch.stack([(torch.rand(shape, generator=g) * 2.0 - 1.0) * bound for g in generators])

        weights = []
        for i, o in zip(sizes[:-1], sizes[1:], strict=True):
            bound = 1.0 / math.sqrt(i)  # nn.Linear's default (kaiming_uniform with a=sqrt(5))
            weights.append((uniform((i, o), bound).transpose(1, 2), uniform((1, o), bound)[:, 0]))
        return cls(weights, output, compute_dtype)

    @classmethod
    def from_linears(cls, members: Sequence[Sequence[nn.Linear]], output: str = "linear") -> StackedMLP:
        """The stack of ``members`` (one list of ``nn.Linear`` per member, all of one architecture); copies."""
        layers = zip(*members, strict=True)
        return cls([(torch.stack([lin.weight.detach() for lin in layer]),
                     torch.stack([lin.bias.detach() for lin in layer])) for layer in layers], output)

    @property
    def linears(self) -> list[StackedLinear]:
        return [m for m in self.net if isinstance(m, StackedLinear)]

    def weights(self) -> list[torch.Tensor]:
        """The tensors the forward computes with: the parameters, or their cached ``compute_dtype`` copies.

        The copies are leaves (requiring grad where the parameters do): ``gradients`` differentiates with respect
        to them and casts back, which is autocast's gradient of the fp32 parameters.
        """
        params = list(self.parameters())
        if self.compute_dtype is None:
            return params
        if (self._cache is None or any(a is not b for a, b in zip(self._cache[0], params, strict=True))
                or self._cache[1][0].device != params[0].device):  # new parameters, or moved
            copies = [p.detach().to(self.compute_dtype).requires_grad_(p.requires_grad) for p in params]
            self._cache = (params, copies, [p._version for p in params])
        sources, copies, versions = self._cache
        now = [p._version for p in sources]
        if now != versions:
            with torch.no_grad():
                torch._foreach_copy_(copies, [p.detach() for p in sources])
            self._cache = (sources, copies, now)
        return copies

    def forward(self, x: torch.Tensor, params: Sequence[torch.Tensor] | None = None) -> torch.Tensor:
        u = self.pre_activation(x, params)
        return torch.tanh(u) if self.output == "tanh" else u

    def pre_activation(self, x: torch.Tensor, params: Sequence[torch.Tensor] | None = None) -> torch.Tensor:
        """The last layer's output before the output activation (the actor's pre-tanh ``u``).

        ``x`` is cast to the dtype of the weights it meets (``compute_dtype`` unless ``params`` says otherwise).
        """
        params = self.weights() if params is None else params
        return mlp_forward(params, x.to(params[0].dtype))

    def member_state(self, k: int) -> dict[str, torch.Tensor]:
        """Member k's parameters by name (``net.0.weight``, ...), as an ``nn.Sequential`` MLP holds them (copies)."""
        return {name: p[k].detach().clone() for name, p in self.named_parameters()}


def gradients(loss: torch.Tensor, networks: Sequence[nn.Module], extra: Sequence[torch.Tensor] = ()
              ) -> list[torch.Tensor]:
    """fp32 d loss.sum() / d (every parameter of ``networks``, in ``parameters()`` order, then ``extra``).

    A ``StackedMLP`` with a ``compute_dtype`` is differentiated through its cached copies (``weights()``), the
    gradient cast back to the parameter's dtype; only what leads to these tensors is computed.
    """
    leaves = [w for net in networks for m in net.modules() if isinstance(m, StackedMLP) for w in m.weights()]
    leaves += list(extra)
    return [g.float() for g in torch.autograd.grad(loss.sum(), leaves)]
