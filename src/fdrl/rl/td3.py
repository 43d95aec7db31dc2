"""TD3 (Fujimoto et al. 2018) with frozen dynamics-aware embeddings (F-DRL Algorithm 2), batched over K agents.

Section 4.1: actor 2x256 on [s, z(s)] with a tanh output; twin critics 2x256 on [s, a, z(s), z(s, a)];
gamma 0.99, tau 0.005, policy delay 2, batch 256, target smoothing noise 0.2 clipped at 0.5. Every
network is stacked over agents (``fdrl.rl.networks``); the losses below are each agent's mean over its
minibatch, summed over agents, so agent k's gradients (and Adam steps) are exactly those of agent k alone.

Per update, z(s) and z(s') are computed once. The critic target uses z(s', a~) with the smoothed target
action a~ (Algorithm 2 line 17); the actor loss uses z(s, pi(s)) (line 20), so the actor's gradient flows
through the frozen F_phi into the action while F_phi's own parameters stay constant. The actor loss adds
lambda mean(u^2) on its pre-tanh output u (``rl.actor_preactivation_penalty``, ours 0.1, 0 = TD3 as
written), which keeps tanh from saturating (docs/rl.md; docs/experiments/rl-learning-checks.md).

The ``local`` baseline trains its representation end to end (``fdrl.rl.local``): its own Adam at
``representation.learning_rate`` steps E_theta and F_phi with the gradient of the TD loss plus eq 1-8 on
offline rows; the critic Adam steps the critics only.
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Sequence
from typing import NamedTuple

import torch

from fdrl.config import RepresentationSection, RLSection
from fdrl.envs import ACTION_DIM, OBS_DIM
from fdrl.errors import DataError
from fdrl.nn.stacked import StackedMLP, gradients
from fdrl.rl.buffer import Batch
from fdrl.rl.embeddings import StackedRepresentation
from fdrl.rl.local import RepresentationBatch, representation_loss
from fdrl.rl.networks import TwinCritic, agent_generators
from fdrl.rl.optim import Adam


def smoothed_target_action(next_action: torch.Tensor, noise: torch.Tensor, noise_clip: float) -> torch.Tensor:
    """a~ = clip(pi'(s') + clip(eps, -c, c), -1, 1), TD3's target policy smoothing (Algorithm 2 line 15)."""
    return (next_action + noise.clamp(-noise_clip, noise_clip)).clamp(-1.0, 1.0)


def td3_target(rewards: torch.Tensor, dones: torch.Tensor, q1_next: torch.Tensor, q2_next: torch.Tensor,
               gamma: float) -> torch.Tensor:
    """y = r + gamma (1 - done) min(Q1'(s', a~), Q2'(s', a~)), the clipped double-Q target (line 17).

    ``dones`` are terminations only; a time-limit truncation bootstraps like any other step.
    """
    return rewards + gamma * (1.0 - dones) * torch.minimum(q1_next, q2_next)


@torch.no_grad()
def polyak_update(params: Sequence[torch.Tensor], target_params: Sequence[torch.Tensor], tau: float) -> None:
    """theta' <- tau theta + (1 - tau) theta' for every pair (line 21)."""
    torch._foreach_lerp_(list(target_params), list(params), tau)


def per_agent_mse(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error over the minibatch of each agent: ``[K, B], [K, B] -> [K]``."""
    return (prediction - target).pow(2).mean(dim=1)


class Weights(NamedTuple):
    """The tensors an update computes with, in place of the modules' own (``fdrl.rl.graph``'s functional update):
    each a list in ``parameters()`` order, already in the compute dtype."""

    actor: list[torch.Tensor]
    critic: list[torch.Tensor]
    actor_target: list[torch.Tensor]
    critic_target: list[torch.Tensor]


NO_WEIGHTS = Weights(None, None, None, None)
"""The modules' own weights (``StackedMLP.weights()``): the eager update."""


class BatchedTD3:
    """K TD3 agents; agent k is initialised from ``seeds[k]`` exactly as it would be alone.

    ``representation`` is None for raw states (the ``raw`` method). It is frozen for pretrained
    encoders; with ``train_representation`` (the representation section: losses, learning rate) it is trained
    end to end by the TD loss plus eq 1-8 (``local``).
    """

    def __init__(self, seeds: Sequence[int], cfg: RLSection, representation: StackedRepresentation | None,
                 device: torch.device | str, train_representation: RepresentationSection | None = None) -> None:
        self.cfg, self.device, self.agents = cfg, torch.device(device), len(seeds)
        self.representation = representation
        self.representation_cfg = None if representation is None else train_representation
        D = representation.latent_dim if representation is not None else 0
        # rl.precision = bf16: each network computes with a bf16 copy of its weights, recast after each change
        dtype = torch.bfloat16 if cfg.precision == "bf16" else None
        self.actor = StackedMLP.seeded(agent_generators(seeds, 1), [OBS_DIM + D, *cfg.hidden, ACTION_DIM], "tanh",
                                       dtype)
        self.critic = TwinCritic(agent_generators(seeds, 2), agent_generators(seeds, 3),
                                 OBS_DIM + ACTION_DIM + 2 * D, cfg.hidden, dtype)
        self.actor.to(self.device)
        self.critic.to(self.device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_params = list(self.actor.parameters())
        self.critic_params = list(self.critic.parameters())
        self.actor_optimizer = Adam(self.actor_params, lr=cfg.learning_rate)
        self.critic_optimizer = Adam(self.critic_params, lr=cfg.learning_rate)
        self.trained_representation: list[torch.Tensor] = []
        self.representation_optimizer: Adam | None = None
        if self.representation_cfg is not None:  # local: E_theta and F_phi with pretraining's optimiser settings
            self.trained_representation = [p for p in representation.parameters() if p.requires_grad]
            self.representation_optimizer = Adam(self.trained_representation,
                                                 lr=self.representation_cfg.learning_rate)
        self.updates = 0
        self.recording = False  # fdrl.rl.graph: a CUDA graph of the update is being recorded

    # ------------------------------------------------------------------ inputs of the networks

    def _autocast(self):
        if self.cfg.precision == "bf16":
            # no cast cache while a CUDA graph records (torch.cuda.graph's rule for autocast; results are the same)
            return torch.autocast(self.device.type, dtype=torch.bfloat16, cache_enabled=not self.recording)
        return contextlib.nullcontext()

    def actor_input(self, s: torch.Tensor, z: torch.Tensor | None) -> torch.Tensor:
        """[s, z(s)] (or s for raw states)."""
        return s if z is None else torch.cat([s, z], dim=-1)

    def critic_input(self, s: torch.Tensor, a: torch.Tensor, z: torch.Tensor | None) -> torch.Tensor:
        """[s, a, z(s), z(s, a)] (or [s, a] for raw states)."""
        if z is None:
            return torch.cat([s, a], dim=-1)
        return torch.cat([s, a, z, self.representation.z_sa(z, a)], dim=-1)

    def embed(self, s: torch.Tensor) -> torch.Tensor | None:
        return None if self.representation is None else self.representation.z(s)

    @torch.no_grad()
    def act(self, observations: torch.Tensor) -> torch.Tensor:
        """The deterministic action pi(s, z(s)) of each agent for ``observations [K, N, 39] -> [K, N, 4]``.

        Always fp32 (``rl.precision`` is the precision of the updates): one row per agent is too small for
        bf16 to pay for its casts.
        """
        return self.actor(self.actor_input(observations, self.embed(observations)), self.actor_params)

    # ------------------------------------------------------------------ one TD3 update of every agent

    @property
    def trains_representation(self) -> bool:
        """Whether E_theta and F_phi learn during RL (``local``); then ``update`` needs offline rows."""
        return self.representation_optimizer is not None

    def update(self, batch: Batch, target_noise: torch.Tensor,
               representation_batch: RepresentationBatch | None = None) -> dict[str, torch.Tensor]:
        """One critic update, and every ``policy_delay``-th call an actor and target update (lines 12-22).

        ``target_noise [K, B, 4]`` is each agent's unclipped N(0, target_noise^2) draw. ``local`` also takes
        ``representation_batch`` (offline rows for eq 1-8) and steps E_theta and F_phi with the gradient of
        TD loss + representation loss. Returns the per-agent losses ``[K]`` (``actor_loss`` only on delayed
        updates; ``representation_*`` terms for ``local``).
        """
        critic_loss, z = self.critic_loss(batch, target_noise)
        losses = {"critic_loss": critic_loss.detach()}
        if not self.trains_representation:
            self.critic_optimizer.step(gradients(critic_loss, [self.critic]))
        else:
            if representation_batch is None:
                raise ValueError("a BatchedTD3 that trains its representation needs a representation_batch")
            rep_loss, rep_terms = representation_loss(self.representation, self.representation_cfg,
                                                      representation_batch)
            critic_grads, rep_grads = self.end_to_end_gradients(critic_loss + rep_loss)
            self.critic_optimizer.step(critic_grads)  # the critics: TD loss only (eq 1-8 do not reach them)
            self.representation_optimizer.step(rep_grads)  # E_theta, F_phi: TD loss + eq 1-8
            losses |= rep_terms

        self.updates += 1
        if self.updates % self.cfg.policy_delay == 0:
            actor_loss, actor_terms = self.actor_loss(batch.observations, z)
            # gradients for the actor only: the critics' (and F_phi's) weight gradients are never computed
            self.actor_optimizer.step(gradients(actor_loss, [self.actor]))
            self.update_targets()
            losses["actor_loss"] = actor_loss.detach()
            losses |= actor_terms
        return losses

    def critic_loss(self, batch: Batch, target_noise: torch.Tensor, weights: Weights = NO_WEIGHTS
                    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(critic loss [K], z(s)), lines 13-18.

        z(s) and z(s') are computed once per update; with a frozen representation no graph is built for them.
        For ``local`` z(s) keeps its graph (the TD loss reaches E_theta and F_phi); the target's z(s') does not.
        ``weights``: tensors in place of the networks' own (``Weights``).
        """
        cfg = self.cfg
        s, a, r, s_next, done = batch
        with self._autocast():
            with torch.set_grad_enabled(self.trains_representation):
                z = self.embed(s)
            with torch.no_grad():
                z_next = self.embed(s_next)
                a_next = smoothed_target_action(self.actor_target(self.actor_input(s_next, z_next),
                                                                  weights.actor_target),
                                                target_noise, cfg.target_noise_clip)
                q1_next, q2_next = self.critic_target(self.critic_input(s_next, a_next, z_next), weights.critic_target)
                y = td3_target(r, done, q1_next.float(), q2_next.float(), cfg.gamma)

            q1, q2 = self.critic(self.critic_input(s, a, z), weights.critic)
            critic_loss = per_agent_mse(q1.float(), y) + per_agent_mse(q2.float(), y)
        return critic_loss, z

    def end_to_end_gradients(self, loss: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """``local``: the gradients of ``loss`` (TD loss + eq 1-8) for the critics and for E_theta and F_phi."""
        grads = gradients(loss, [self.critic], self.trained_representation)
        n = len(self.critic_params)
        return grads[:n], grads[n:]

    def actor_loss(self, s: torch.Tensor, z: torch.Tensor | None, weights: Weights = NO_WEIGHTS
                   ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Per-agent actor loss [K] and its terms: -Q1(s, pi(s)) (line 20) + lambda mean(u^2).

        Q1 sees [s, pi(s), z(s), z(s, pi(s))] with z(s) detached. ``u`` is the actor's pre-tanh output
        (pi = tanh(u)) and lambda is ``rl.actor_preactivation_penalty`` (0 = TD3 as written): Adam moves
        a weight by ~lr per update however small its gradient, so while dQ/da keeps its sign ``u`` grows
        until tanh'(u) vanishes and that action dimension stops learning; the penalty pulls it back. The
        terms (detached) are ``actor_q_loss`` and ``actor_preactivation`` = mean(u^2), logged either way.
        """
        with self._autocast():
            z_actor = None if z is None else z.detach()
            u = self.actor.pre_activation(self.actor_input(s, z_actor), weights.actor)
            q_loss = -self.critic.q1(self.critic_input(s, torch.tanh(u), z_actor), weights.critic)
            q_loss = q_loss.float().mean(dim=1)
        preactivation = u.float().pow(2).mean(dim=(1, 2))
        penalty = self.cfg.actor_preactivation_penalty
        loss = q_loss + penalty * preactivation if penalty > 0 else q_loss
        return loss, {"actor_q_loss": q_loss.detach(), "actor_preactivation": preactivation.detach()}

    def update_targets(self) -> None:
        """Polyak averaging of both target networks (line 21)."""
        polyak_update(self.actor_params, list(self.actor_target.parameters()), self.cfg.tau)
        polyak_update(list(self.critic.parameters()), list(self.critic_target.parameters()), self.cfg.tau)

    # ------------------------------------------------------------------ checkpoints

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Every tensor of the agents: networks, targets, representation, Adam moments and steps."""
        state = {}
        for name, module in self._modules().items():
            state.update({f"{name}.{k}": v for k, v in module.state_dict().items()})
        for name, opt in self._optimizers().items():
            state.update({f"{name}.{k}": v for k, v in opt.state_dict().items()})
        state["updates"] = torch.tensor([self.updates], dtype=torch.int64)
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        if "actor.layers.0.weight" in state:
            raise DataError("the checkpoint stores its networks in the old [K, in, out] layout (actor.layers.*), "
                            "from before fdrl.nn.stacked; delete the run's rl checkpoint.safetensors to start over")
        for name, module in self._modules().items():
            prefix = f"{name}."
            module.load_state_dict({k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)})
        if self.trains_representation and "representation_optimizer.0.exp_avg" not in state:
            raise DataError("the checkpoint holds no representation_optimizer (it predates local's own representation "
                            "optimiser); delete rl/local/checkpoint.safetensors to start over")
        for name, opt in self._optimizers().items():
            prefix = f"{name}."
            opt.load_state_dict({k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)})
        self.updates = int(state["updates"][0])

    def _optimizers(self) -> dict[str, Adam]:
        optimizers = {"actor_optimizer": self.actor_optimizer, "critic_optimizer": self.critic_optimizer}
        if self.representation_optimizer is not None:
            optimizers["representation_optimizer"] = self.representation_optimizer
        return optimizers

    def _modules(self) -> dict[str, torch.nn.Module]:
        modules = {"actor": self.actor, "critic": self.critic, "actor_target": self.actor_target,
                   "critic_target": self.critic_target}
        if self.representation is not None:
            modules["representation"] = self.representation
        return modules
