"""The ``sale`` method: TD3 with TD7's SALE (Fujimoto et al., NeurIPS 2023, "For SALE: State-Action Representation
Learning for Deep RL"; code sfujim/TD7, TD7.py), trained end to end on the replay buffer, no pretraining.

As published (``TD7.Encoder``, ``Agent.train``), per agent:

- z_s = AvgL1Norm(f(s)) and z_sa = g([z_s, a]); f and g are MLPs 39 -> 256 -> 256 -> 256 and 260 -> 256 -> 256 ->
  256 with ELU (``rl.sale_latent_dim``, ``rl.sale_encoder_hidden``, ``rl.sale_encoder_activation``);
  AvgL1Norm(x) = x / max(mean_i |x_i|, 1e-8).
- Their loss is MSE(z_sa, stopgrad z_s(s')) with z_s(s') from the current f under no_grad, one Adam step
  (``rl.sale_learning_rate`` = 3e-4) per RL update on that update's replay minibatch, taken first; no actor or
  critic gradient reaches f or g.
- Actor and critics read a fixed copy of the encoders (``fixed``) for s, and a second, older one
  (``fixed_target``) for s' in the TD target; every ``rl.encoder_refresh_every`` = 250 updates
  fixed_target <- fixed <- the current encoders (TD7's ``target_update_rate``): the mechanism
  ``fdrl.rl.encoder_training.DecoupledEncoders``, which ``rl.encoder_training = decoupled`` shares.
- Inputs (``fdrl.rl.networks``, ``rl.input_layout = sale``): critics [AvgL1Norm(W [s, a]), z_sa, z_s] with ELU
  hidden layers (``rl.sale_critic_activation``), actor [AvgL1Norm(W s), z_s] with ReLU.

Left out on purpose: LAP (prioritised replay with the Huber loss) and policy checkpoints, which are TD7's other
parts and not about representations; also TD7's target value clipping and its hard target-network copies every
250 updates: the actor and critic targets stay TD3's Polyak averages, and TD3's settings (exploration noise,
batch, policy delay, the actor pre-activation penalty) are the run's, as for every other method.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from fdrl.config import RLSection
from fdrl.envs import ACTION_DIM, OBS_DIM
from fdrl.nn.stacked import StackedMLP
from fdrl.rl.buffer import Batch
from fdrl.rl.encoder_training import DecoupledEncoders
from fdrl.rl.networks import agent_generators, avg_l1_norm


class SaleEncoders(nn.Module):
    """K agents' SALE encoders: ``z(s [K,B,39]) -> [K,B,D]`` = AvgL1Norm(f(s)); ``z_sa(z, a)`` = g([z, a])."""

    def __init__(self, generators: Sequence[torch.Generator], cfg: RLSection) -> None:
        super().__init__()
        D, hidden, activation = cfg.sale_latent_dim, cfg.sale_encoder_hidden, cfg.sale_encoder_activation
        self.state = StackedMLP.seeded(generators, [OBS_DIM, *hidden, D], activation=activation)
        self.state_action = StackedMLP.seeded(generators, [D + ACTION_DIM, *hidden, D], activation=activation)
        self.latent_dim = D

    def z(self, s: torch.Tensor) -> torch.Tensor:
        return avg_l1_norm(self.state(s))

    def z_sa(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.state_action(torch.cat([z, a], dim=-1))


def sale_loss(encoders: SaleEncoders, batch: Batch) -> torch.Tensor:
    """Each agent's MSE(z_sa(z(s), a), stopgrad z(s')) over its minibatch and the D dimensions ``[K]``
    (``F.mse_loss``'s mean, as TD7)."""
    with torch.no_grad():
        target = encoders.z(batch.next_observations)
    prediction = encoders.z_sa(encoders.z(batch.observations), batch.actions)
    return (prediction - target).pow(2).mean(dim=(1, 2))


class SALE(DecoupledEncoders):
    """The encoders, their Adam and the two fixed copies that TD3 reads (``BatchedTD3(sale=True)``; the fixed copies
    and their refresh: ``fdrl.rl.encoder_training.DecoupledEncoders``)."""

    def __init__(self, seeds: Sequence[int], cfg: RLSection, device: torch.device, graphed: bool = False) -> None:
        super().__init__(SaleEncoders(agent_generators(seeds, 5), cfg).to(device), cfg.encoder_refresh_every,
                         cfg.sale_learning_rate, "sale", graphed)

    def step(self, batch: Batch) -> torch.Tensor:
        """One Adam step of the encoders on ``sale_loss``; the per-agent loss ``[K]`` (detached)."""
        loss = sale_loss(self.encoders, batch)
        self.take_step(loss)
        return loss.detach()
