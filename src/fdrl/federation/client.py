"""One client's round (Algorithm 1, lines 3-7, and eq 14), for any number of clients in one stack.

A stack row is a ``Member``: one client of one pretraining seed (``fdrl.federation.seeds``). The embedded
runner passes every member of a round, all seeds of a method, in one ``ClientStack`` (one batched network
step); a Flower ``ClientApp`` passes a stack of one. Both call ``client_round`` and ``finish_clients``, so
the two engines train every client identically for the same seeds.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from fdrl.config import Config
from fdrl.data import ClientData, Transitions
from fdrl.federation.aggregation import interpolate
from fdrl.federation.protocol import (
    POOLED_CLIENT,
    ClientReply,
    Member,
    final_fit_seed,
    init_seed,
    round_seed,
    shared_names,
)
from fdrl.federation.seeds import pretraining_seed
from fdrl.representation.final_fit import fit_dynamics
from fdrl.representation.local_training import ClientStack, validation_diagnostics
from fdrl.representation.model import save_representation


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


def create_stack(config: Config, seeds: Sequence[int], device: str, compiled: bool = False):
    """A ``ClientStack`` with one row per entry of ``seeds`` (pretraining seed indices): row i starts from
    theta^0 of its pretraining seed (every client of a seed starts from the same networks, Algorithm 1).

    ``compiled``: train with the compiled step (decide with ``representation.step.use_compiled_step``).
    """
    inits = [init_seed(pretraining_seed(config.run.seed, k)) for k in seeds]
    return ClientStack.create(config.representation, inits, device, compiled)


def initial_global(config: Config, device: str = "cpu", seed: int = 0) -> dict[str, np.ndarray]:
    """theta^0 of pretraining seed ``seed``: the shared parameters the server broadcasts in its round 1."""
    stack = create_stack(config, [seed], device)
    params = to_numpy(stack.get_params(0))
    return {n: params[n] for n in shared_names(params, config.federation.share_dynamics)}


def client_round(stack, members: Sequence[Member], data: Sequence[ClientData],
                 global_params: Mapping[int, Mapping[str, np.ndarray]], round_number: int,
                 config: Config) -> list[ClientReply]:
    """Eq 14 with the received global parameters, ``local_epochs`` of local training, the summary e_i.

    ``stack`` holds ``len(members)`` clients in the order of ``members``; ``global_params`` maps each
    pretraining seed to its global parameters. After the call the stack holds each client's new local state.
    Returns one reply per member (shared arrays, summary, losses, held-out diagnostics).
    """
    seeds = [round_seed(pretraining_seed(config.run.seed, m.seed), m.client, round_number) for m in members]
    for i, member in enumerate(members):
        local = to_numpy(stack.get_params(i))
        stack.set_params(i, interpolate(global_params[member.seed], local, config.federation.global_mix))
    losses = stack.train_round([d.train for d in data], config.representation.local_epochs, seeds)
    validation = [d.validation for d in data]
    summaries = np.asarray(stack.summaries(validation, seeds), dtype=np.float64)
    diagnostics = stack.validation_diagnostics(validation, seeds)
    replies = []
    for i, member in enumerate(members):
        params = to_numpy(stack.get_params(i))
        names = shared_names(params, config.federation.share_dynamics)
        replies.append(ClientReply(member.client, {n: params[n] for n in names}, summaries[i],
                                   [{k: float(v) for k, v in epoch.items()} for epoch in losses[i]],
                                   len(data[i].train), diagnostics[i]))
    return replies


def finish_clients(stack, members: Sequence[Member], data: Sequence[ClientData], paths: Sequence[Path],
                   global_params: Mapping[int, Mapping[str, np.ndarray]], config: Config
                   ) -> list[dict[str, dict[str, float]]]:
    """After the last round: eq 14 with the final global parameters, the final F_phi fit, each encoder file.

    The final fit (``representation.final_dynamics_epochs``, ``fdrl.representation.final_fit``) trains F_phi
    on the frozen exported encoder; the exported E_theta is exactly eq 14's. Returns, per member, the held-out
    diagnostics of the exported pair before and after the fit (the same wrong-action draw for both).
    """
    rep = config.representation
    out = []
    for i, (member, part, path) in enumerate(zip(members, data, paths, strict=True)):
        local = to_numpy(stack.get_params(i))
        stack.set_params(i, interpolate(global_params[member.seed], local, config.federation.global_mix))
        exported = stack.member(i)
        seed = final_fit_seed(pretraining_seed(config.run.seed, member.seed), member.client)
        before = validation_diagnostics(exported, part.validation, np.random.default_rng(seed))
        fit_dynamics(exported, part.train, rep, rep.final_dynamics_epochs, np.random.default_rng(seed + 1))
        after = validation_diagnostics(exported, part.validation, np.random.default_rng(seed))
        save_representation(path, exported)
        out.append({"before": before, "after": after})
    return out
