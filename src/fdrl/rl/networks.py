"""TD3's networks over K agents, built from the package's one stacked module (``fdrl.nn.stacked.StackedMLP``).

Agent k's weights are slice ``[k]`` of every parameter (``nn.Linear``'s layout, ``[K, out, in]``), drawn from
the agent's own seeded generator with ``nn.Linear``'s default initialisation, so an agent is initialised
identically whether it is trained alone or in a batch.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from fdrl.nn.stacked import StackedMLP


class TwinCritic(nn.Module):
    """TD3's two Q-networks of K agents fused into one stacked MLP of 2K members.

    Members ``[0, K)`` are the agents' first critics, ``[K, 2K)`` their second, so both critics of all
    agents cost one batched matmul per layer; ``q1`` evaluates only the first critics (actor loss).
    """

    def __init__(self, generators_q1: Sequence[torch.Generator], generators_q2: Sequence[torch.Generator],
                 in_features: int, hidden: Sequence[int], compute_dtype: torch.dtype | None = None) -> None:
        super().__init__()
        self.agents = len(generators_q1)
        self.net = StackedMLP.seeded([*generators_q1, *generators_q2], [in_features, *hidden, 1],
                                     compute_dtype=compute_dtype)

    def forward(self, x: torch.Tensor, params: Sequence[torch.Tensor] | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """``x [K, B, in] -> (q1 [K, B], q2 [K, B])``; ``params`` in place of the weights (``StackedMLP.forward``)."""
        q = self.net(x.repeat(2, 1, 1), params).squeeze(-1)
        return q[: self.agents], q[self.agents :]

    def q1(self, x: torch.Tensor, params: Sequence[torch.Tensor] | None = None) -> torch.Tensor:
        """The first critics only: ``x [K, B, in] -> q1 [K, B]``."""
        params = self.net.weights() if params is None else params
        return self.net(x, [p[: self.agents] for p in params]).squeeze(-1)


def agent_generators(seeds: Sequence[int], stream: int) -> list[torch.Generator]:
    """One torch generator per agent for network ``stream`` (actor, critic 1, ...), seeded from the agent's seed."""
    return [torch.Generator().manual_seed(int(seed) * 1_000_003 + stream) for seed in seeds]
