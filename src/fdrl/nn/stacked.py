"""N independent MLPs as one stack of parameters: the one network module of the representation and RL stages.

Member k's weights are slice ``[k]`` of every parameter, in ``nn.Linear``'s layout (weight ``[N, out, in]``,
bias ``[N, out]``, contiguous), so ``x [N, B, in] -> y [N, B, out]`` is one ``torch.baddbmm`` per layer for all
members, and no operation mixes members: member k's numbers do not depend on which members share its stack. The
layers sit in an ``nn.Sequential`` with an activation between them (``net.0``, ``net.2``, ...), so a member's
parameters carry the names of an ``nn.Sequential`` MLP (``net.0.weight``, ``net.4.bias``).

The parameters are plain fp32 tensors; ``rl.precision = bf16`` is ``torch.autocast`` around the computation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

ACTIVATIONS = {"relu": nn.ReLU, "elu": nn.ELU}
"""The hidden activations a stack may use: ReLU (the paper's networks), ELU (TD7's encoders and critics)."""


def mlp_forward(layers: Sequence[torch.Tensor], x: torch.Tensor, activation: str = "relu") -> torch.Tensor:
    """A stacked MLP's last pre-activation: ``layers`` = [W_0 [N, out, in], b_0 [N, out], W_1, ...]."""
    count = len(layers) // 2
    for k in range(count):
        x = torch.baddbmm(layers[2 * k + 1].unsqueeze(1), x, layers[2 * k].transpose(1, 2))
        if k < count - 1:
            # (in place on the fresh matmul output: baddbmm's backward does not need it)
            x = x.relu_() if activation == "relu" else nn.functional.elu(x)
    return x


def seeded_layers(generators: Sequence[torch.Generator], sizes: Sequence[int]
                  ) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """The (weight ``[N, out, in]``, bias ``[N, out]``) of each layer ``sizes[i] -> sizes[i + 1]``, member k drawn
    from ``generators[k]`` with ``nn.Linear``'s default bounds U(+-1/sqrt(in)) (kaiming_uniform with a=sqrt(5))."""
    def uniform(shape: tuple[int, ...], bound: float) -> torch.Tensor:
        return torch.stack([(torch.rand(shape, generator=g) * 2.0 - 1.0) * bound for g in generators])

    layers = []
    for i, o in zip(sizes[:-1], sizes[1:], strict=True):
        bound = 1.0 / math.sqrt(i)
        layers.append((uniform((i, o), bound).transpose(1, 2), uniform((1, o), bound)[:, 0]))
    return layers


class StackedLinear(nn.Module):
    """N linear layers ``y_k = x_k W_k^T + b_k``; weight ``[N, out, in]``, bias ``[N, out]``."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor) -> None:
        super().__init__()
        self.weight = nn.Parameter(weight.detach().contiguous())
        self.bias = nn.Parameter(bias.detach().contiguous())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias.unsqueeze(1), x, self.weight.transpose(1, 2))


class StackedMLP(nn.Module):
    """N MLPs ``sizes[0] -> ... -> sizes[-1]`` with ``activation`` (ReLU or ELU) between layers and an optional
    tanh output.

    ``forward(x, params)`` may be given other tensors in place of the parameters (``[W_0, b_0, W_1, ...]``,
    the order of ``parameters()``), e.g. a slice of the members.
    """

    def __init__(self, weights: Sequence[tuple[torch.Tensor, torch.Tensor]], output: str = "linear",
                 activation: str = "relu") -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for k, (weight, bias) in enumerate(weights):
            layers += [StackedLinear(weight, bias)] + ([ACTIVATIONS[activation]()] if k < len(weights) - 1 else [])
        self.net = nn.Sequential(*layers)
        self.output, self.activation = output, activation

    @classmethod
    def seeded(cls, generators: Sequence[torch.Generator], sizes: Sequence[int], output: str = "linear",
               activation: str = "relu") -> StackedMLP:
        """Member k drawn from ``generators[k]`` with ``nn.Linear``'s default bounds (``seeded_layers``)."""
        return cls(seeded_layers(generators, sizes), output, activation)

    @property
    def linears(self) -> list[StackedLinear]:
        return [m for m in self.net if isinstance(m, StackedLinear)]

    def forward(self, x: torch.Tensor, params: Sequence[torch.Tensor] | None = None) -> torch.Tensor:
        u = self.pre_activation(x, params)
        return torch.tanh(u) if self.output == "tanh" else u

    def pre_activation(self, x: torch.Tensor, params: Sequence[torch.Tensor] | None = None) -> torch.Tensor:
        """The last layer's output before the output activation (the actor's pre-tanh ``u``)."""
        return mlp_forward(list(self.net.parameters()) if params is None else params, x, self.activation)

    def member_state(self, k: int) -> dict[str, torch.Tensor]:
        """Member k's parameters by name (``net.0.weight``, ...), as an ``nn.Sequential`` MLP holds them (copies)."""
        return {name: p[k].detach().clone() for name, p in self.named_parameters()}
