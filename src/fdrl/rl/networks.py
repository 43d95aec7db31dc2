"""TD3's networks over K agents, built from the package's one stacked module (``fdrl.nn.stacked.StackedMLP``).

Agent k's weights are slice ``[k]`` of every parameter (``nn.Linear``'s layout, ``[K, out, in]``), drawn from
the agent's own seeded generator with ``nn.Linear``'s default initialisation, so an agent is initialised
identically whether it is trained alone or in a batch.

Two input layouts (``rl.input_layout``): ``concat``, Algorithm 2's actor on [s, z(s)] and critics on
[s, a, z(s), z(s, a)]; ``sale``, TD7's (Fujimoto et al. 2023, sfujim/TD7 TD7.py): the raw input goes through a
learned linear ``projection`` W normalised by AvgL1Norm, beside the embeddings: actor [AvgL1Norm(W s), z(s)],
critics [AvgL1Norm(W [s, a]), z(s, a), z(s)]. W is each network's first layer (trained by the TD3 losses).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from fdrl.nn.stacked import StackedMLP, mlp_forward, seeded_layers


def avg_l1_norm(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """AvgL1Norm(x) = x / max(mean_i |x_i|, eps) over the last dimension (TD7's ``AvgL1Norm``)."""
    return x / x.abs().mean(dim=-1, keepdim=True).clamp_min(eps)


def _projected(projection: Sequence[torch.Tensor] | None, raw: torch.Tensor, embeddings: Sequence[torch.Tensor]
               ) -> torch.Tensor:
    """[raw, *embeddings] (concat), or [AvgL1Norm(W raw + b), *embeddings] with ``projection`` = [W, b] (sale)."""
    head = raw if projection is None else avg_l1_norm(mlp_forward(projection, raw))
    return torch.cat([head, *embeddings], dim=-1) if embeddings else head


class Actor(StackedMLP):
    """pi(s, z(s)) = tanh(u) of K agents: a tanh-output ``StackedMLP`` on the layout's input; with
    ``projection_width`` the sale layout's W ``[K, width, state_dim]`` (``projection``, drawn after the MLP)."""

    def __init__(self, generators: Sequence[torch.Generator], state_dim: int, latent_dim: int,
                 hidden: Sequence[int], action_dim: int, projection_width: int | None = None) -> None:
        width = state_dim if projection_width is None else projection_width
        super().__init__(seeded_layers(generators, [width + latent_dim, *hidden, action_dim]), "tanh")
        self.projection = (None if projection_width is None
                           else StackedMLP(seeded_layers(generators, [state_dim, projection_width])))

    def policy(self, s: torch.Tensor, z: torch.Tensor | None) -> torch.Tensor:
        """``s [K, B, 39], z [K, B, D] (or None) -> a [K, B, 4]``."""
        return torch.tanh(self.policy_pre_activation(s, z))

    def policy_pre_activation(self, s: torch.Tensor, z: torch.Tensor | None) -> torch.Tensor:
        """The pre-tanh output u (``rl.actor_preactivation_penalty``)."""
        projection = None if self.projection is None else list(self.projection.parameters())
        return self.pre_activation(_projected(projection, s, [] if z is None else [z]))


class TwinCritic(nn.Module):
    """TD3's two Q-networks of K agents fused into one stacked MLP of 2K members.

    Members ``[0, K)`` are the agents' first critics, ``[K, 2K)`` their second, so both critics of all
    agents cost one batched matmul per layer; ``q1`` evaluates only the first critics (actor loss).
    """

    def __init__(self, generators_q1: Sequence[torch.Generator], generators_q2: Sequence[torch.Generator],
                 in_features: int, hidden: Sequence[int], activation: str = "relu",
                 projection: tuple[int, int] | None = None) -> None:
        """``in_features``: the MLP's input width; ``projection`` = (raw width, projected width) for sale."""
        super().__init__()
        self.agents = len(generators_q1)
        generators = [*generators_q1, *generators_q2]
        self.net = StackedMLP.seeded(generators, [in_features, *hidden, 1], activation=activation)
        self.projection = None if projection is None else StackedMLP.seeded(generators, list(projection))

    def inputs(self, s: torch.Tensor, a: torch.Tensor, embeddings: Sequence[torch.Tensor]) -> torch.Tensor:
        """The layout's input of both critics ``[2K, B, in]``."""
        sa = torch.cat([s, a], dim=-1).repeat(2, 1, 1)
        projection = None if self.projection is None else list(self.projection.parameters())
        return _projected(projection, sa, [e.repeat(2, 1, 1) for e in embeddings])

    def forward(self, s: torch.Tensor, a: torch.Tensor, embeddings: Sequence[torch.Tensor] = ()
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(q1 [K, B], q2 [K, B])`` of [s, a] beside ``embeddings`` (e.g. z(s), z(s, a))."""
        q = self.net(self.inputs(s, a, embeddings)).squeeze(-1)
        return q[: self.agents], q[self.agents :]

    def q1(self, s: torch.Tensor, a: torch.Tensor, embeddings: Sequence[torch.Tensor] = ()) -> torch.Tensor:
        """The first critics only: ``q1 [K, B]``."""
        K = self.agents
        sa = torch.cat([s, a], dim=-1)
        projection = None if self.projection is None else [p[:K] for p in self.projection.parameters()]
        x = _projected(projection, sa, list(embeddings))
        return self.net(x, [p[:K] for p in self.net.parameters()]).squeeze(-1)


def agent_generators(seeds: Sequence[int], stream: int) -> list[torch.Generator]:
    """One torch generator per agent for network ``stream`` (actor, critic 1, ...), seeded from the agent's seed."""
    return [torch.Generator().manual_seed(int(seed) * 1_000_003 + stream) for seed in seeds]
