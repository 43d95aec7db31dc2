"""What the server keeps on disk: one log per round, TensorBoard scalars and the resume checkpoint.

``pretrain/<method>/seed<k>/rounds/round_XXXX.json`` is written by ``write_round`` (section 4.5: the
report stacks the weights into W, R x N). ``pretrain/<method>/seed<k>/state.npz`` holds, after every
completed round, the round number, the global parameters and (embedded engine) every client's state arrays,
written atomically: a killed run restarts from the last completed round and never redoes one.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fdrl.federation.client import to_numpy
from fdrl.federation.protocol import Member
from fdrl.io import load_arrays, save_arrays, write_json
from fdrl.layout import RunLayout
from fdrl.live import log_scalars

SEP = "::"


def round_path(layout: RunLayout, method: str, round_number: int, seed: int = 0) -> Path:
    return layout.rounds(method, seed) / f"round_{round_number:04d}.json"


def state_path(layout: RunLayout, method: str, seed: int = 0) -> Path:
    return layout.pretraining(method, seed) / "state.npz"


def write_round(layout: RunLayout, method: str, log: dict[str, Any], seed: int = 0) -> None:
    """Write one round's log file of pretraining seed ``seed`` and its TensorBoard scalars (weights,
    similarity, losses, held-out diagnostics)."""
    write_json(round_path(layout, method, log["round"], seed), log)
    scalars = {"effective_clients": log["effective_clients"], "similarity_spread": log["similarity_spread"],
               "excluded_clients": len(log["excluded"])}
    for client, weight, sim in zip(log["clients"], log["weights"], log["similarity"], strict=True):
        scalars[f"weight/{client}"] = weight
        if sim is not None:
            scalars[f"similarity/{client}"] = sim
    for client, epochs in log["losses"].items():
        if epochs:
            for term in epochs[-1]:
                scalars[f"loss_{term}/{client}"] = float(np.mean([e[term] for e in epochs]))
    for client, values in (log.get("diagnostics") or {}).items():  # held-out F_phi vs the trivial predictor
        for key, value in values.items():
            if value is not None:
                scalars[f"diagnostic_{key}/{client}"] = float(value)
    log_scalars(layout.tensorboard / "pretrain" / method / f"seed{seed}", log["round"], scalars)


@dataclass
class ServerState:
    """The resume point: last completed round, global parameters, client states (may be empty)."""

    round: int
    global_params: dict[str, np.ndarray]
    clients: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)


def save_state(layout: RunLayout, method: str, state: ServerState, seed: int = 0) -> None:
    arrays = {"round": np.asarray(state.round, dtype=np.int64)}
    arrays |= {f"global{SEP}{k}": v for k, v in state.global_params.items()}
    for client, client_arrays in state.clients.items():
        arrays |= {f"client{SEP}{client}{SEP}{k}": np.asarray(v) for k, v in client_arrays.items()}
    save_arrays(state_path(layout, method, seed), arrays)


def load_state(layout: RunLayout, method: str, seed: int = 0) -> ServerState | None:
    """The last saved ``ServerState`` of ``method``'s pretraining seed ``seed``, or None before its first round."""
    path = state_path(layout, method, seed)
    if not path.is_file():
        return None
    arrays = load_arrays(path)
    state = ServerState(int(arrays.pop("round")), {})
    for key, value in arrays.items():
        kind, _, rest = key.partition(SEP)
        if kind == "global":
            state.global_params[rest] = value
        else:
            client, _, name = rest.partition(SEP)
            state.clients.setdefault(client, {})[name] = value
    return state


def client_states(stack, group: list[Member]) -> dict[Member, dict[str, np.ndarray]]:
    """Every member's ``state_arrays`` from a stack (parameters, optimiser moments, step counters)."""
    return {m: to_numpy(stack.state_arrays(i)) for i, m in enumerate(group)}


def restore_clients(stack, group: list[Member], states: Mapping[Member, Mapping[str, np.ndarray]]) -> None:
    for i, member in enumerate(group):
        stack.load_state_arrays(i, dict(states[member]))
