"""TD3 (Fujimoto et al. 2018) with frozen dynamics-aware embeddings (F-DRL Algorithm 2), batched over K agents.

Section 4.1: actor 2x256 on [s, z(s)] with a tanh output; twin critics 2x256 on [s, a, z(s), z(s, a)];
gamma 0.99, tau 0.005, policy delay 2, batch 256, target smoothing noise 0.2 clipped at 0.5. Every
network is stacked over agents (``fdrl.rl.networks``); the losses below are each agent's mean over its
minibatch, summed over agents, so agent k's gradients (and Adam steps) are exactly those of agent k alone.

``BatchedTD3.update_step`` is the one update, read top to bottom as CleanRL's ``td3_continuous_action.py``: the
smoothed target action, the clipped double-Q target, the critic loss and step, and every ``policy_delay``-th
update the actor loss and step and Polyak averaging of the targets (one lerp per tensor). It is made fast the
way LeanRL does it (pytorch-labs/LeanRL ``td3_continuous_action_torchcompile.py``): ``torch.optim.Adam``
(``fdrl.rl.optim``: fused eagerly, capturable in a graph) and, with ``rl.update_graph``, that same function
under ``torch.compile`` or recorded into a CUDA graph (``fdrl.rl.graph``). ``rl.precision = bf16`` is
``torch.autocast`` around the losses (the parameters and Adam stay fp32).

Per update, z(s) and z(s') are computed once. The critic target uses z(s', a~) with the smoothed target
action a~ (Algorithm 2 line 17); the actor loss uses z(s, pi(s)) (line 20), so the actor's gradient flows
through the frozen F_phi into the action while F_phi's own parameters stay constant. The actor loss adds
lambda mean(u^2) on its pre-tanh output u (``rl.actor_preactivation_penalty``, ours 0.1, 0 = TD3 as
written), which keeps tanh from saturating (docs/rl.md; docs/experiments/rl-learning-checks.md).

The ``local`` baseline trains its representation end to end (``fdrl.rl.local``): its own Adam at
``representation.learning_rate`` steps E_theta and F_phi with the gradient of the TD loss plus eq 1-8 on
offline rows; the critic Adam steps the critics only. The ``sale`` method (``fdrl.rl.sale``) trains its encoders
on their own loss first in every update, and the networks read its fixed copies (s: ``representation``, s':
``target_representation``). With ``rl.encoder_training = decoupled`` (``fdrl.rl.encoder_training``) a pretrained
representation trains the same way: its own step on eq 1-8 of replay rows first, fixed copies for the networks.
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Sequence

import torch

from fdrl.config import RepresentationSection, RLSection
from fdrl.devices import resolve_precision
from fdrl.envs import ACTION_DIM, OBS_DIM
from fdrl.errors import DataError
from fdrl.rl.buffer import Batch
from fdrl.rl.embeddings import StackedRepresentation
from fdrl.rl.encoder_training import DecoupledEncoders, ReplayRepresentation
from fdrl.rl.local import RepresentationBatch, representation_loss
from fdrl.rl.networks import Actor, TwinCritic, agent_generators
from fdrl.rl.optim import adam_state, load_adam_state, make_adam
from fdrl.rl.sale import SALE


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
    """theta' <- theta' + tau (theta - theta') = tau theta + (1 - tau) theta' for every pair (line 21)."""
    for target, param in zip(target_params, params, strict=True):
        target.lerp_(param, tau)


def per_agent_mse(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error over the minibatch of each agent: ``[K, B], [K, B] -> [K]``."""
    return (prediction - target).pow(2).mean(dim=1)


class BatchedTD3:
    """K TD3 agents; agent k is initialised from ``seeds[k]`` exactly as it would be alone.

    ``representation`` is None for raw states (the ``raw`` method). It is frozen for pretrained
    encoders; with ``train_representation`` (the representation section: losses, learning rate) it is trained
    end to end by the TD loss plus eq 1-8 (``local``). ``sale``: TD7's SALE encoders (``fdrl.rl.sale``; then
    ``representation`` is None). ``decoupled`` (``rl.encoder_training = decoupled``: the representation section
    whose eq 1-8 it trains on): the pretrained ``representation`` keeps training on replay rows, decoupled from the
    TD loss (``fdrl.rl.encoder_training.ReplayRepresentation``; it is modified). With ``rl.update_graph =
    cudagraph`` the optimisers are capturable (``fdrl.rl.optim``).
    """

    def __init__(self, seeds: Sequence[int], cfg: RLSection, representation: StackedRepresentation | None,
                 device: torch.device | str, train_representation: RepresentationSection | None = None,
                 sale: bool = False, decoupled: RepresentationSection | None = None) -> None:
        if decoupled is not None and (sale or train_representation is not None):
            raise ValueError("decoupled trains a pretrained representation; sale and local train their own")
        self.cfg, self.device, self.agents = cfg, torch.device(device), len(seeds)
        self.precision, self.precision_note = resolve_precision(cfg.precision, self.device)
        graphed = cfg.update_graph == "cudagraph" and train_representation is None and decoupled is None
        self.sale = SALE(seeds, cfg, self.device, graphed) if sale else None
        self.decoupled = (None if decoupled is None or representation is None
                          else ReplayRepresentation(representation, decoupled, cfg.encoder_refresh_every))
        if self.own_encoders is not None:  # the networks read the fixed copies (s) and the fixed target copies (s')
            representation = self.own_encoders.fixed
        self.representation = representation
        self.target_representation = (representation if self.own_encoders is None
                                      else self.own_encoders.fixed_target)
        self.representation_cfg = None if representation is None else train_representation
        # sale reads TD7's layout; a pretrained (or local) representation reads rl.input_layout's
        self.layout = "sale" if sale else ("concat" if representation is None else cfg.input_layout)
        D = representation.latent_dim if representation is not None else 0
        projected = self.layout == "sale" and representation is not None
        width = cfg.hidden[0]
        self.actor = Actor(agent_generators(seeds, 1), OBS_DIM, D, cfg.hidden, ACTION_DIM,
                           width if projected else None)
        critic_in = (width if projected else OBS_DIM + ACTION_DIM) + 2 * D
        self.critic = TwinCritic(agent_generators(seeds, 2), agent_generators(seeds, 3), critic_in, cfg.hidden,
                                 cfg.sale_critic_activation if sale else "relu",
                                 (OBS_DIM + ACTION_DIM, width) if projected else None)
        self.actor.to(self.device)
        self.critic.to(self.device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_params = list(self.actor.parameters())
        self.critic_params = list(self.critic.parameters())
        self.actor_optimizer = make_adam(self.actor_params, cfg.learning_rate, graphed)
        self.critic_optimizer = make_adam(self.critic_params, cfg.learning_rate, graphed)
        self.trained_representation: list[torch.Tensor] = []
        self.representation_optimizer: torch.optim.Adam | None = None
        if self.representation_cfg is not None:  # local: E_theta and F_phi with pretraining's optimiser settings
            self.trained_representation = [p for p in representation.parameters() if p.requires_grad]
            self.representation_optimizer = make_adam(self.trained_representation,
                                                      self.representation_cfg.learning_rate)
        self.updates = 0

    # ------------------------------------------------------------------ inputs of the networks

    def autocast(self) -> contextlib.AbstractContextManager:
        """bf16 autocast for ``precision`` bf16 (no cast cache: every weight is cast once per use anyway, and a
        cache may not live across a CUDA graph's capture), else nothing."""
        if self.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16, cache_enabled=False)
        return contextlib.nullcontext()

    def embed(self, s: torch.Tensor) -> torch.Tensor | None:
        """z(s) (None for raw states)."""
        return None if self.representation is None else self.representation.z(s)

    def critic_embeddings(self, representation, z: torch.Tensor | None, a: torch.Tensor) -> list[torch.Tensor]:
        """What the critics read beside [s, a]: [z(s), z(s, a)] (Algorithm 2), [z(s, a), z(s)] (TD7's order)."""
        if z is None:
            return []
        z_sa = representation.z_sa(z, a)
        return [z_sa, z] if self.layout == "sale" else [z, z_sa]

    @torch.no_grad()
    def act(self, observations: torch.Tensor) -> torch.Tensor:
        """The deterministic action pi(s, z(s)) of each agent for ``observations [K, N, 39] -> [K, N, 4]``.

        Always fp32 (``rl.precision`` is the precision of the updates): one row per agent is too small for
        bf16 to pay for its casts.
        """
        return self.actor.policy(observations, self.embed(observations))

    # ------------------------------------------------------------------ one TD3 update of every agent

    @property
    def own_encoders(self) -> DecoupledEncoders | None:
        """The encoders trained on their own loss that the networks read through fixed copies (``sale``,
        ``rl.encoder_training = decoupled``), or None."""
        return self.sale if self.sale is not None else self.decoupled

    @property
    def trains_representation(self) -> bool:
        """Whether E_theta and F_phi learn during RL (``local``); then ``update`` needs offline rows."""
        return self.representation_optimizer is not None

    @property
    def needs_representation_batch(self) -> bool:
        """Whether ``update`` takes a ``representation_batch``: ``local``'s offline rows, or for ``rl.encoder_training
        = decoupled`` the replay rows of its encoder step (``fdrl.rl.encoder_training.replay_representation_batch``,
        the update's minibatch as its first batch)."""
        return self.trains_representation or self.decoupled is not None

    def next_update_changes_acting(self) -> bool:
        """Whether the next update changes what acting reads: the actor (a ``policy_delay``-th update), ``local``'s
        representation (every update) or the fixed encoder copies (a refresh)."""
        own = self.own_encoders
        return (self.next_update_has_actor() or self.trains_representation
                or (own is not None and own.refreshes_after(self.updates + 1)))

    def next_update_has_actor(self) -> bool:
        """Whether the next update is a ``policy_delay``-th one (actor and targets too)."""
        return (self.updates + 1) % self.cfg.policy_delay == 0

    def update(self, batch: Batch, target_noise: torch.Tensor,
               representation_batch: RepresentationBatch | None = None) -> dict[str, torch.Tensor]:
        """``update_step`` of the next update, then ``finish_update``; the per-agent losses ``[K]``."""
        if self.needs_representation_batch and representation_batch is None:
            raise ValueError("a BatchedTD3 that trains its representation needs a representation_batch")
        losses = self.update_step(batch, target_noise, self.next_update_has_actor(), representation_batch)
        self.finish_update()
        return losses

    def update_step(self, batch: Batch, target_noise: torch.Tensor, with_actor: bool,
                    representation_batch: RepresentationBatch | None = None) -> dict[str, torch.Tensor]:
        """One TD3 update of every agent (Algorithm 2 lines 12-22), in place; the per-agent losses ``[K]``.

        ``target_noise [K, B, 4]`` is each agent's unclipped N(0, target_noise^2) draw. ``with_actor``: also the
        actor and the targets (a ``policy_delay``-th update). ``local`` also takes ``representation_batch``
        (offline rows for eq 1-8) and steps E_theta and F_phi with the gradient of TD loss + eq 1-8. Returns
        ``critic_loss`` (and ``actor_loss`` with its terms on delayed updates; ``representation_*`` for ``local``
        and ``rl.encoder_training = decoupled``, ``encoder_loss`` for ``sale``). ``decoupled`` steps its encoder on
        eq 1-8 of ``representation_batch`` (replay rows, the first batch ``batch``) before the TD update.
        """
        cfg = self.cfg
        losses = {}
        if self.sale is not None:  # TD7: the encoders' own step first, on the same minibatch
            losses["encoder_loss"] = self.sale.step(batch)
        elif self.decoupled is not None:  # the same design: eq 1-8 on replay rows, before the TD update
            losses |= self.decoupled.step(representation_batch)
        critic_loss, z = self.critic_loss(batch, target_noise)
        losses["critic_loss"] = critic_loss.detach()
        total = critic_loss.sum()
        if self.trains_representation:  # local: eq 1-8 on offline rows, for E_theta and F_phi only
            rep_loss, rep_terms = representation_loss(self.representation, self.representation_cfg,
                                                      representation_batch)
            total = total + rep_loss.sum()
            losses |= rep_terms
            self.representation_optimizer.zero_grad()
        self.critic_optimizer.zero_grad()
        total.backward(inputs=self.critic_params + self.trained_representation)
        self.critic_optimizer.step()
        if self.trains_representation:
            self.representation_optimizer.step()

        if with_actor:
            actor_loss, actor_terms = self.actor_loss(batch.observations, z)
            self.actor_optimizer.zero_grad()
            # gradients for the actor only: the critics' (and F_phi's) weight gradients are never computed
            actor_loss.sum().backward(inputs=self.actor_params)
            self.actor_optimizer.step()
            polyak_update(self.actor_params, list(self.actor_target.parameters()), cfg.tau)
            polyak_update(self.critic_params, list(self.critic_target.parameters()), cfg.tau)
            losses["actor_loss"] = actor_loss.detach()
            losses |= actor_terms
        return losses

    def finish_update(self) -> None:
        """Count the update; ``sale`` and ``rl.encoder_training = decoupled`` refresh their fixed encoder copies on
        schedule (``rl.encoder_refresh_every``)."""
        self.updates += 1
        if self.own_encoders is not None:
            self.own_encoders.maybe_refresh(self.updates)

    def critic_loss(self, batch: Batch, target_noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(critic loss [K], z(s)), lines 13-18: a~ from the target actor, y from the target critics' minimum,
        both critics' squared error to y.

        z(s) and z(s') are computed once per update; with a frozen representation no graph is built for them.
        For ``local`` z(s) keeps its graph (the TD loss reaches E_theta and F_phi); the target's z(s') does not.
        """
        s, a, r, s_next, done = batch
        with self.autocast():
            with torch.set_grad_enabled(self.trains_representation):
                z = self.embed(s)
            with torch.no_grad():
                z_next = None if self.target_representation is None else self.target_representation.z(s_next)
                a_next = smoothed_target_action(self.actor_target.policy(s_next, z_next), target_noise,
                                                self.cfg.target_noise_clip)
                next_embeddings = self.critic_embeddings(self.target_representation, z_next, a_next)
                q1_next, q2_next = self.critic_target(s_next, a_next, next_embeddings)
                y = td3_target(r, done, q1_next.float(), q2_next.float(), self.cfg.gamma)
            q1, q2 = self.critic(s, a, self.critic_embeddings(self.representation, z, a))
            return per_agent_mse(q1.float(), y) + per_agent_mse(q2.float(), y), z

    def actor_loss(self, s: torch.Tensor, z: torch.Tensor | None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Per-agent actor loss [K] and its terms: -Q1(s, pi(s)) (line 20) + lambda mean(u^2).

        Q1 sees [s, pi(s), z(s), z(s, pi(s))] with z(s) detached. ``u`` is the actor's pre-tanh output
        (pi = tanh(u)) and lambda is ``rl.actor_preactivation_penalty`` (0 = TD3 as written): Adam moves
        a weight by ~lr per update however small its gradient, so while dQ/da keeps its sign ``u`` grows
        until tanh'(u) vanishes and that action dimension stops learning; the penalty pulls it back. The
        terms (detached) are ``actor_q_loss`` and ``actor_preactivation`` = mean(u^2), logged either way.
        """
        with self.autocast():
            z = None if z is None else z.detach()
            u = self.actor.policy_pre_activation(s, z)
            pi = torch.tanh(u)
            q_loss = -self.critic.q1(s, pi, self.critic_embeddings(self.representation, z, pi)).float().mean(dim=1)
        preactivation = u.float().pow(2).mean(dim=(1, 2))
        penalty = self.cfg.actor_preactivation_penalty
        loss = q_loss + penalty * preactivation if penalty > 0 else q_loss
        return loss, {"actor_q_loss": q_loss.detach(), "actor_preactivation": preactivation.detach()}

    # ------------------------------------------------------------------ checkpoints

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Every tensor of the agents: networks, targets, representation, Adam moments and steps."""
        state = {}
        for name, module in self.networks().items():
            state.update({f"{name}.{k}": v for k, v in module.state_dict().items()})
        for name, opt in self.optimizers().items():
            state.update({f"{name}.{k}": v for k, v in adam_state(opt).items()})
        state["updates"] = torch.tensor([self.updates], dtype=torch.int64)
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        if "actor.layers.0.weight" in state:
            raise DataError("the checkpoint stores its networks in the old [K, in, out] layout (actor.layers.*), "
                            "from before fdrl.nn.stacked; delete the run's rl checkpoint.safetensors to start over")
        for name, module in self.networks().items():
            prefix = f"{name}."
            tensors = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
            if not tensors:
                raise DataError(f"the checkpoint holds no {name} tensors: another method or rl.encoder_training "
                                f"wrote it; delete the run's rl checkpoint.safetensors to start over")
            module.load_state_dict(tensors)
        if self.trains_representation and "representation_optimizer.0.exp_avg" not in state:
            raise DataError("the checkpoint holds no representation_optimizer (it predates local's own representation "
                            "optimiser); delete rl/local/checkpoint.safetensors to start over")
        for name, opt in self.optimizers().items():
            prefix = f"{name}."
            load_adam_state(opt, {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)})
        self.updates = int(state["updates"][0])

    def optimizers(self) -> dict[str, torch.optim.Adam]:
        """Every optimiser by checkpoint prefix."""
        optimizers = {"actor_optimizer": self.actor_optimizer, "critic_optimizer": self.critic_optimizer}
        if self.representation_optimizer is not None:
            optimizers["representation_optimizer"] = self.representation_optimizer
        if self.own_encoders is not None:
            optimizers |= self.own_encoders.optimizers()
        return optimizers

    def networks(self) -> dict[str, torch.nn.Module]:
        """Every module whose tensors a checkpoint holds, by checkpoint prefix."""
        modules = {"actor": self.actor, "critic": self.critic, "actor_target": self.actor_target,
                   "critic_target": self.critic_target}
        if self.own_encoders is not None:
            modules |= self.own_encoders.networks()
        elif self.representation is not None:
            modules["representation"] = self.representation
        return modules
