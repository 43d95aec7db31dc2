"""The embedded engine (default): every client of a round trained in one batched ``ClientStack``.

Deterministic for a seed, resumable after every round, and the fast path on one machine. It calls
the same client function (``client.client_round``) and server function (``strategies.server_round``)
as the Flower app. If the batched step raises, each client is retried alone from its state before
the round, so one failing client is excluded (and logged) instead of stopping the run.
"""

from __future__ import annotations

from collections.abc import Sequence

from fdrl.config import Config
from fdrl.data import ClientData
from fdrl.federation.client import client_round, create_stack, finish_clients, to_numpy
from fdrl.federation.methods import encoder_paths, method_clients, publish_encoders, summary_dim
from fdrl.federation.protocol import ClientReply, shared_names
from fdrl.federation.records import ServerState, client_states, load_state, restore_clients, save_state, write_round
from fdrl.federation.strategies import server_round
from fdrl.federation.validation import ReplySpec
from fdrl.layout import RunLayout
from fdrl.progress import NULL_PROGRESS, Progress


def robust_client_round(stack, clients: Sequence[str], data: Sequence[ClientData], global_params: dict,
                        round_number: int, config: Config, device: str) -> tuple[list[ClientReply], dict[str, str]]:
    """``client_round`` over the whole stack; if it raises, each client alone, excluding those that raise.

    Returns the replies and ``client -> reason`` for the clients that failed; a failed client keeps
    its state from before the round. Client i alone is bitwise identical to client i in the stack.
    """
    before = client_states(stack, list(clients))
    try:
        return client_round(stack, clients, data, global_params, round_number, config), {}
    except Exception:  # noqa: BLE001 - any client-side error: find which client raised
        pass
    replies, failures = [], {}
    for i, client in enumerate(clients):
        single = create_stack(config, 1, device)
        single.load_state_arrays(0, before[client])
        try:
            replies += client_round(single, [client], [data[i]], global_params, round_number, config)
            stack.load_state_arrays(i, to_numpy(single.state_arrays(0)))
        except Exception as exc:  # noqa: BLE001
            failures[client] = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
            stack.load_state_arrays(i, before[client])
    return replies, failures


def run_embedded(config: Config, layout: RunLayout, method: str, device: str = "cpu",
                 progress: Progress = NULL_PROGRESS) -> None:
    """Run (or resume) ``method``'s rounds in-process and write every client's encoder file."""
    clients, data = method_clients(config, layout, method)
    stack = create_stack(config, len(clients), device)
    state = load_state(layout, method)
    if state is None:
        params = to_numpy(stack.get_params(0))
        state = ServerState(0, {n: params[n] for n in shared_names(params, config.federation.share_dynamics)})
    else:
        restore_clients(stack, clients, state.clients)
    spec = ReplySpec.from_params(state.global_params, summary_dim(config), config.federation.update_norm_bound)
    rounds = config.federation.rounds
    name = f"pretrain {method}"
    progress.start(name, rounds)
    progress.advance(name, state.round)
    global_params = state.global_params
    for round_number in range(state.round + 1, rounds + 1):
        replies, failures = robust_client_round(stack, clients, data, global_params, round_number, config, device)
        outcome = server_round(method, round_number, clients, replies, failures, global_params, spec,
                               config.federation)
        global_params = outcome.global_params
        write_round(layout, method, outcome.log)
        save_state(layout, method, ServerState(round_number, global_params, client_states(stack, clients)))
        progress.advance(name)
    paths = encoder_paths(layout, method, clients)
    finish_clients(stack, paths, global_params, config)
    publish_encoders(config, layout, method)

