"""The TD3 update of ``BatchedTD3`` as one function of fixed tensors, for ``torch.compile`` and CUDA graphs
(``rl.update_graph``), after LeanRL's TD3 (pytorch-labs/LeanRL): static shapes, preallocated inputs, Adam and
Polyak inside the graph.

``update_step`` is Algorithm 2 lines 12-22 for every agent, written with ``BatchedTD3``'s own losses (its
``critic_loss`` and ``actor_loss`` given the parameters as ``Weights``), the fused Adam kernel that
``fdrl.rl.optim.Adam`` steps (``torch._fused_adam_``, same arguments, same moments and step counters; under compile
the same formula elementwise, which inductor fuses) and ``polyak_update``. Every write is in place into the
trainer's own tensors (networks, targets, Adam state), so checkpoints, acting and evaluation see them as after an
eager update. The minibatch is gathered from the replay
table inside the step, from indices drawn on the host (copied into a preallocated tensor) or, with
``rl.device_sampling``, drawn in the step from the agents' counter-based streams (``fdrl.rl.sampling``).
Two variants exist per shape: the critic update, and the critic + actor + target update of every
``policy_delay``-th call.

Modes: ``eager`` runs the function as it is (the reference: equal to ``BatchedTD3.update`` bit for bit);
``compile`` under ``torch.compile`` (inductor; ``reduce-overhead``, i.e. with CUDA graphs, on a GPU; equal to
eager to float rounding: inductor fuses and reorders arithmetic); ``cudagraph`` records the eager function once
per variant into a ``torch.cuda.CUDAGraph`` and replays it (CUDA only; the same kernels as eager). The
representation must be frozen (or absent): ``local`` trains its encoder with offline rows and stays eager.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
import torch
from torch.autograd.graph import increment_version

from fdrl.envs import ACTION_DIM
from fdrl.errors import ConfigError
from fdrl.representation.step import has_cpp_compiler
from fdrl.rl import sampling
from fdrl.rl.buffer import StackedReplayBuffer
from fdrl.rl.optim import Adam, in_param_strides
from fdrl.rl.td3 import BatchedTD3, Weights, polyak_update

MODES = ("off", "compile", "cudagraph")
"""``rl.update_graph``: off = ``BatchedTD3.update`` (the modules, eager)."""
CRITIC_TERMS = ("critic_loss",)
ACTOR_TERMS = ("actor_loss", "actor_q_loss", "actor_preactivation")


class AdamTensors(NamedTuple):
    """One ``fdrl.rl.optim.Adam``'s tensors: parameters, moments and step counters (its own, not copies)."""

    params: list[torch.Tensor]
    exp_avgs: list[torch.Tensor]
    exp_avg_sqs: list[torch.Tensor]
    steps: list[torch.Tensor]
    lr: float
    betas: tuple[float, float]
    eps: float

    @classmethod
    def of(cls, opt: Adam) -> AdamTensors:
        group = opt.optimizer.param_groups[0]
        return cls(opt.params, opt.exp_avgs, opt.exp_avg_sqs, opt.steps, float(group["lr"]), tuple(group["betas"]),
                   float(group["eps"]))


class Draws(NamedTuple):
    """Where an update's minibatch comes from: host indices ``[K, B]`` and noise ``[K, B, 4]`` (preallocated,
    filled before each call), or the agents' ``keys`` with the update ``counter`` and the buffer's ``size``."""

    indices: torch.Tensor
    noise: torch.Tensor
    keys: torch.Tensor
    counter: torch.Tensor
    size: torch.Tensor


@torch.no_grad()
def adam_step(opt: AdamTensors, grads: Sequence[torch.Tensor]) -> None:
    """``fdrl.rl.optim.Adam.step`` in tensors: step counters first, then the fused kernel (as ``torch.optim.Adam``);
    under compile the same update written elementwise (inductor cannot functionalise the fused kernel; it fuses
    these loops itself): m = b1 m + (1 - b1) g, v = b2 v + (1 - b2) g^2,
    p -= lr / (1 - b1^t) m / (sqrt(v) / sqrt(1 - b2^t) + eps)."""
    torch._foreach_add_(opt.steps, 1)
    (b1, b2), lr, eps = opt.betas, opt.lr, opt.eps
    if torch.compiler.is_compiling():
        for p, g, m, v, t in zip(opt.params, grads, opt.exp_avgs, opt.exp_avg_sqs, opt.steps, strict=True):
            m.lerp_(g, 1.0 - b1)
            v.mul_(b2).addcmul_(g, g, value=1.0 - b2)
            denom = v.sqrt() / torch.sqrt(1.0 - b2**t) + eps
            p.sub_(m / denom * (lr / (1.0 - b1**t)))
        return
    torch._fused_adam_(opt.params, in_param_strides(opt.params, grads), opt.exp_avgs, opt.exp_avg_sqs, [], opt.steps,
                       amsgrad=False, lr=lr, beta1=b1, beta2=b2, weight_decay=0.0, eps=eps, maximize=False,
                       grad_scale=None, found_inf=None)


def _grad(objective: Callable, params: list[torch.Tensor]) -> tuple[list[torch.Tensor], tuple]:
    """d objective / d params and its auxiliary output: ``torch.func.grad`` under compile, else autograd."""
    if torch.compiler.is_compiling():
        grads, aux = torch.func.grad(objective, has_aux=True)(params)
        return list(grads), aux
    with torch.enable_grad():
        leaves = [p.detach().requires_grad_() for p in params]
        total, aux = objective(leaves)
        return list(torch.autograd.grad(total, leaves)), aux


def update_step(td3: BatchedTD3, critic: AdamTensors, actor: AdamTensors, buffer: StackedReplayBuffer,
                draws: Draws, device_sampling: bool, with_actor: bool) -> torch.Tensor:
    """One TD3 update of every agent in place; the losses ``[terms, K]`` (``CRITIC_TERMS`` then ``ACTOR_TERMS``
    when ``with_actor``). The minibatch: ``buffer.sample`` of the drawn indices, inside the step."""
    cfg = td3.cfg
    dtype = torch.bfloat16 if cfg.precision == "bf16" else torch.float32
    B = draws.indices.shape[1]
    if device_sampling:
        indices, noise = sampling.draws(draws.keys, draws.counter, draws.size, B, draws.noise.shape[-1],
                                        cfg.target_noise)
    else:
        indices, noise = draws.indices, draws.noise
    batch = buffer.sample(indices)

    def cast(tensors: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        return [t.to(dtype) for t in tensors]

    targets = cast(td3.actor_target.parameters()), cast(td3.critic_target.parameters())

    def critic_objective(params: list[torch.Tensor]):
        loss, z = td3.critic_loss(batch, noise, Weights(None, cast(params), *targets))
        return loss.sum(), (loss.detach(), *(() if z is None else (z.detach(),)))  # func.grad's aux: tensors only

    grads, (critic_loss, *z) = _grad(critic_objective, critic.params)
    z = z[0] if z else None
    adam_step(critic, grads)
    if not with_actor:
        return critic_loss[None]
    critic_now = cast(critic.params)

    def actor_objective(params: list[torch.Tensor]):
        loss, terms = td3.actor_loss(batch.observations, z, Weights(cast(params), critic_now, None, None))
        return loss.sum(), (loss.detach(), terms["actor_q_loss"], terms["actor_preactivation"])

    grads, (actor_loss, q_loss, preactivation) = _grad(actor_objective, actor.params)
    adam_step(actor, grads)
    polyak_update(actor.params, list(td3.actor_target.parameters()), cfg.tau)
    polyak_update(critic.params, list(td3.critic_target.parameters()), cfg.tau)
    return torch.stack([critic_loss, actor_loss, q_loss, preactivation])


_COMPILED: dict[str, Callable[..., torch.Tensor]] = {}


def compiled_update_step(mode: str) -> Callable[..., torch.Tensor]:
    """``update_step`` under ``torch.compile`` (static shapes, one graph) in inductor ``mode``; shared by every
    trainer of the process (compiled on first call per shape and variant)."""
    if mode not in _COMPILED:
        _COMPILED[mode] = torch.compile(update_step, fullgraph=True, dynamic=False, mode=mode)
    return _COMPILED[mode]


class GraphedUpdate:
    """``BatchedTD3.update`` for ``rl.update_graph`` = compile or cudagraph (or ``eager``: the functional reference)
    on ``buffer``'s rows; ``__call__(indices, noise)`` takes the host draws (``None`` with ``device_sampling``).

    The losses come back as ``BatchedTD3.update``'s dict (copies). ``td3.updates`` counts as there; a graph is
    recorded again when the optimisers' tensors were replaced (``load_state_dict``).
    """

    def __init__(self, td3: BatchedTD3, buffer: StackedReplayBuffer, mode: str, device_sampling: bool,
                 seeds: Sequence[int]) -> None:
        if mode not in ("eager", "compile", "cudagraph"):
            raise ValueError(f"GraphedUpdate mode {mode!r} is not eager, compile or cudagraph")
        if td3.trains_representation:
            raise ValueError("the graphed update covers frozen (or no) representations; local's update is eager")
        if mode == "cudagraph" and td3.device.type != "cuda":
            raise ConfigError(f"rl.update_graph = cudagraph needs a CUDA device, not {td3.device}; use compile or off")
        if mode == "compile" and td3.device.type == "cpu" and not has_cpp_compiler():
            raise ConfigError("rl.update_graph = compile needs a C++ compiler on the CPU (g++ or clang++, or CXX "
                              "set); install one or set rl.update_graph=off")
        self.td3, self.buffer, self.mode, self.device_sampling = td3, buffer, mode, device_sampling
        K, B, device = td3.agents, td3.cfg.batch_size, td3.device
        self.draws = Draws(torch.zeros(K, B, dtype=torch.int64, device=device),
                           torch.zeros(K, B, ACTION_DIM, device=device), sampling.agent_keys(seeds, device),
                           torch.zeros((), dtype=torch.int64, device=device),
                           torch.zeros((), dtype=torch.int64, device=device))
        self._graphs: dict[bool, tuple[object, torch.Tensor, list[torch.Tensor]]] = {}

    def optimizer_tensors(self) -> tuple[AdamTensors, AdamTensors]:
        return AdamTensors.of(self.td3.critic_optimizer), AdamTensors.of(self.td3.actor_optimizer)

    def _mark_static(self) -> None:
        """compile on a GPU (CUDA graphs of inductor): the tensors the graphs read and write stay where they are,
        so the graph replays on them instead of copying them in (the replay table would be GBs per step)."""
        if self.mode == "compile" and self.td3.device.type == "cuda":
            for t in (*self._mutable(), self.buffer.table, self.buffer._offsets, *self.draws):
                torch._dynamo.mark_static_address(t)

    def _function(self) -> Callable[..., torch.Tensor]:
        if self.mode == "compile":
            return compiled_update_step("reduce-overhead" if self.td3.device.type == "cuda" else "default")
        return update_step

    def _mutable(self) -> list[torch.Tensor]:
        """Every tensor an update writes: networks, targets, Adam moments and steps."""
        td3 = self.td3
        out = [*td3.actor_target.parameters(), *td3.critic_target.parameters()]
        for opt in self.optimizer_tensors():
            out += [*opt.params, *opt.exp_avgs, *opt.exp_avg_sqs, *opt.steps]
        return out

    def _replay(self, with_actor: bool) -> torch.Tensor:
        """cudagraph: replay the variant's graph, recording it first (warm-up on a side stream, then the
        state restored: the warm-up's updates do not count)."""
        state = self._mutable()
        graph = self._graphs.get(with_actor)
        if graph is None or any(a is not b for a, b in zip(graph[2], state, strict=True)):
            def run() -> torch.Tensor:
                return update_step(self.td3, *self.optimizer_tensors(), self.buffer, self.draws,
                                   self.device_sampling, with_actor)

            saved = [t.detach().clone() for t in state]
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side):
                for _ in range(2):
                    run()
            torch.cuda.current_stream().wait_stream(side)
            with torch.no_grad():
                torch._foreach_copy_(state, saved)
            recorded = torch.cuda.CUDAGraph()
            self.td3.recording = True
            try:
                with torch.cuda.graph(recorded):
                    out = run()
            finally:
                self.td3.recording = False
            graph = self._graphs[with_actor] = (recorded, out, state)
        graph[0].replay()
        return graph[1]

    def __call__(self, indices: np.ndarray | None = None, noise: torch.Tensor | None = None
                 ) -> dict[str, torch.Tensor]:
        td3 = self.td3
        with_actor = (td3.updates + 1) % td3.cfg.policy_delay == 0
        if not self.device_sampling:
            self.draws.indices.copy_(torch.as_tensor(indices))
            self.draws.noise.copy_(noise)
        self.draws.counter.fill_(td3.updates)
        self.draws.size.fill_(self.buffer.size)
        if self.mode == "cudagraph":
            out = self._replay(with_actor)
        else:
            self._mark_static()
            out = self._function()(td3, *self.optimizer_tensors(), self.buffer, self.draws, self.device_sampling,
                                   with_actor)
        td3.updates += 1
        increment_version(self._mutable())  # the modules' bf16 weight caches recast after in-place changes
        names = CRITIC_TERMS + (ACTOR_TERMS if with_actor else ())
        return {name: out[i].clone() for i, name in enumerate(names)}
