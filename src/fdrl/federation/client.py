"""One client's round (Algorithm 1, lines 3-7, and eq 14), for any number of clients in one stack.

The embedded runner passes all N clients of a round in one ``ClientStack`` (one batched network step);
a Flower ``ClientApp`` passes a stack of one. Both call ``client_round`` and ``finish_clients``, so
the two engines train every client identically for the same seeds.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from fdrl.config import Config
from fdrl.data import ClientData, Transitions
from fdrl.federation.aggregation import interpolate
from fdrl.federation.protocol import POOLED_CLIENT, ClientReply, init_seed, round_seed, shared_names


def to_numpy(params: Mapping[str, object]) -> dict[str, np.ndarray]:
    """A name -> array dict as numpy (torch tensors are detached and copied to the CPU)."""
    out = {}
    for name, value in params.items():
        if hasattr(value, "detach"):
            value = value.detach().cpu().numpy()
        out[name] = np.array(value, copy=True)
    return out


def pooled_data(parts: Sequence[ClientData]) -> ClientData:
    """The centralized baseline's single client: every task's train and validation splits pooled."""
    return ClientData(POOLED_CLIENT, Transitions.concatenate([p.train for p in parts]),
                      Transitions.concatenate([p.validation for p in parts]))


def create_stack(config: Config, size: int, device: str, compiled: bool = False):
    """A ``ClientStack`` of ``size`` clients that all start from theta^0 (the same init seed).

    ``compiled``: train with the compiled step (decide with ``representation.step.use_compiled_step``).
    """
    from fdrl.representation.local_training import ClientStack

    return ClientStack.create(config.representation, [init_seed(config.run.seed)] * size, device, compiled)


def initial_global(config: Config, device: str = "cpu") -> dict[str, np.ndarray]:
    """theta^0: the shared parameters every client starts from (what the server broadcasts in round 1)."""
    stack = create_stack(config, 1, device)
    params = to_numpy(stack.get_params(0))
    return {n: params[n] for n in shared_names(params, config.federation.share_dynamics)}


def client_round(stack, clients: Sequence[str], data: Sequence[ClientData], global_params: Mapping[str, np.ndarray],
                 round_number: int, config: Config) -> list[ClientReply]:
    """Eq 14 with the received global parameters, ``local_epochs`` of local training, the summary e_i.

    ``stack`` holds ``len(clients)`` clients in the order of ``clients``; after the call it holds
    each client's new local state. Returns one reply per client (shared arrays, summary, losses).
    """
    seeds = [round_seed(config.run.seed, client, round_number) for client in clients]
    for i in range(len(clients)):
        local = to_numpy(stack.get_params(i))
        stack.set_params(i, interpolate(global_params, local, config.federation.global_mix))
    losses = stack.train_round([d.train for d in data], config.representation.local_epochs, seeds)
    summaries = np.asarray(stack.summaries([d.validation for d in data], seeds), dtype=np.float64)
    replies = []
    for i, client in enumerate(clients):
        params = to_numpy(stack.get_params(i))
        names = shared_names(params, config.federation.share_dynamics)
        replies.append(ClientReply(client, {n: params[n] for n in names}, summaries[i],
                                   [{k: float(v) for k, v in epoch.items()} for epoch in losses[i]],
                                   len(data[i].train)))
    return replies


def finish_clients(stack, paths: Sequence[Path], global_params: Mapping[str, np.ndarray], config: Config) -> None:
    """After the last round: eq 14 with the final global parameters, then each client's encoder file."""
    for i, path in enumerate(paths):
        local = to_numpy(stack.get_params(i))
        stack.set_params(i, interpolate(global_params, local, config.federation.global_mix))
        stack.export(i, path)
