"""``rl.update_graph``: ``BatchedTD3.update_step``, the one TD3 update, compiled or recorded into CUDA graphs, after
LeanRL's TD3 (pytorch-labs/LeanRL ``td3_continuous_action_torchcompile.py``: ``torch.compile`` of the update
functions, CUDA graphs of them, ``torch.optim.Adam`` with ``capturable`` tensors inside).

The function is the same as ``off``'s: ``step`` gathers the minibatch from the replay table (indices drawn on the
host, copied into a preallocated tensor, or with ``rl.device_sampling`` drawn inside from the agents'
counter-based streams, ``fdrl.rl.sampling``) and calls ``update_step``. Every write is in place into the trainer's
own tensors (networks, targets, Adam state), so checkpoints, acting and evaluation see them as after an eager
update. Two variants exist per shape: the critic update, and the critic + actor + target update of every
``policy_delay``-th call.

Modes: ``compile`` runs ``step`` under ``torch.compile`` (inductor; equal to off to float rounding: inductor fuses
and reorders arithmetic); ``cudagraph`` records ``step`` once per variant into a ``torch.cuda.CUDAGraph`` (after a
warm-up on a side stream, whose updates are undone) and replays it (CUDA only; the same kernels as eager). The
representation must be frozen, absent or ``sale``'s: ``local`` trains its encoder with offline rows and stays eager.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
import torch

from fdrl.envs import ACTION_DIM
from fdrl.errors import ConfigError
from fdrl.representation.step import has_cpp_compiler
from fdrl.rl import sampling
from fdrl.rl.buffer import StackedReplayBuffer
from fdrl.rl.td3 import BatchedTD3


class Draws(NamedTuple):
    """Where an update's minibatch comes from: host indices ``[K, B]`` and noise ``[K, B, 4]`` (preallocated,
    filled before each call), or the agents' ``keys`` with the update ``counter`` and the buffer's ``size``."""

    indices: torch.Tensor
    noise: torch.Tensor
    keys: torch.Tensor
    counter: torch.Tensor
    size: torch.Tensor


def step(td3: BatchedTD3, buffer: StackedReplayBuffer, draws: Draws, device_sampling: bool, with_actor: bool
         ) -> dict[str, torch.Tensor]:
    """One ``td3.update_step`` on ``buffer``'s rows at the drawn indices (drawn here with ``device_sampling``)."""
    if device_sampling:
        indices, noise = sampling.draws(draws.keys, draws.counter, draws.size, draws.indices.shape[1],
                                        draws.noise.shape[-1], td3.cfg.target_noise)
    else:
        indices, noise = draws.indices, draws.noise
    return td3.update_step(buffer.sample(indices), noise, with_actor)


_COMPILED: list[Callable[..., dict[str, torch.Tensor]]] = []


def compiled_step() -> Callable[..., dict[str, torch.Tensor]]:
    """``step`` under ``torch.compile`` (static shapes), shared by every trainer of the process (compiled on first
    call per shape and variant)."""
    if not _COMPILED:
        _COMPILED.append(torch.compile(step, dynamic=False))
    return _COMPILED[0]


class GraphedUpdate:
    """``BatchedTD3.update`` for ``rl.update_graph`` = compile or cudagraph on ``buffer``'s rows;
    ``__call__(indices, noise)`` takes the host draws (``None`` with ``device_sampling``).

    The losses come back as ``BatchedTD3.update``'s dict (copies); ``td3.finish_update`` counts the update as
    there. A graph is recorded again when the optimisers' tensors were replaced (``load_state_dict``).
    """

    def __init__(self, td3: BatchedTD3, buffer: StackedReplayBuffer, mode: str, device_sampling: bool,
                 seeds: Sequence[int]) -> None:
        if mode not in ("compile", "cudagraph"):
            raise ValueError(f"GraphedUpdate mode {mode!r} is not compile or cudagraph")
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
        self._graphs: dict[bool, tuple[torch.cuda.CUDAGraph, dict[str, torch.Tensor], list[torch.Tensor]]] = {}

    def _state(self) -> list[torch.Tensor]:
        """Every tensor an update writes: networks, targets, encoders, Adam moments and steps."""
        tensors = [p for module in self.td3.networks().values() for p in module.parameters()]
        for optimizer in self.td3.optimizers().values():
            tensors += [t for state in optimizer.state.values() for t in state.values()]
        return tensors

    def _replay(self, with_actor: bool) -> dict[str, torch.Tensor]:
        """cudagraph: replay the variant's graph, recording it first (warm-up on a side stream, then the
        state restored: the warm-up's updates do not count)."""
        state = self._state()
        graph = self._graphs.get(with_actor)
        if graph is None or any(a is not b for a, b in zip(graph[2], state, strict=True)):
            def run() -> dict[str, torch.Tensor]:
                return step(self.td3, self.buffer, self.draws, self.device_sampling, with_actor)

            saved = [t.detach().clone() for t in state]
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side):
                for _ in range(2):
                    run()
            torch.cuda.current_stream().wait_stream(side)
            with torch.no_grad():
                for t, s in zip(state, saved, strict=True):
                    t.copy_(s)
            recorded = torch.cuda.CUDAGraph()
            with torch.cuda.graph(recorded):
                out = run()
            graph = self._graphs[with_actor] = (recorded, out, state)
        graph[0].replay()
        return graph[1]

    def __call__(self, indices: np.ndarray | None = None, noise: torch.Tensor | None = None
                 ) -> dict[str, torch.Tensor]:
        td3 = self.td3
        with_actor = td3.next_update_has_actor()
        if not self.device_sampling:
            self.draws.indices.copy_(torch.as_tensor(indices))
            self.draws.noise.copy_(noise)
        self.draws.counter.fill_(td3.updates)
        self.draws.size.fill_(self.buffer.size)
        if self.mode == "cudagraph":
            out = self._replay(with_actor)
        else:
            out = compiled_step()(td3, self.buffer, self.draws, self.device_sampling, with_actor)
        td3.finish_update()
        return {name: value.clone() for name, value in out.items()}
