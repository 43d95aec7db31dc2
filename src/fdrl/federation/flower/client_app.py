"""fdrl's ``ClientApp``: one per SuperNode = one client, a thin layer over ``fdrl.federation.client``.

A train message: the client reads the server's config from the message and its own run directory from
its node config (``run-dir``, required in deployment: a client never reads or writes where the server
tells it; only the simulation engine's ``simulation_app``, one trusted process tree, falls back to the
server's), restores its local state, runs ``client.client_round`` on a stack of one and replies with the
shared arrays, the summary and the losses. It trains on this node's device for ``run.device`` (``auto`` = cuda
where this node has a GPU; ``client_device``); the arrays it exchanges are numpy whatever the device. It keeps its
local state per pretraining seed in ``context.state`` and on its own disk (for resume). An ``EXPORT`` query after
the last round makes it write its encoder file (eq 14 applied). Node config: ``partition-id``, ``num-partitions``,
``run-dir``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from flwr.app import ConfigRecord, Context, Message
from flwr.clientapp import ClientApp

from fdrl.config import Config, load_config
from fdrl.data import ClientData
from fdrl.devices import resolve_device
from fdrl.errors import FederationError, NonFiniteError
from fdrl.federation.client import client_round, create_stack, finish_clients, to_numpy
from fdrl.federation.flower.messages import (
    divergence_to_records,
    export_reply,
    from_record,
    reply_to_records,
    to_record,
)
from fdrl.federation.methods import client_ids, encoder_path, load_client, publish_encoders
from fdrl.federation.protocol import Member
from fdrl.io import load_arrays, save_arrays
from fdrl.layout import RunLayout
from fdrl.representation.step import use_compiled_step

STATE_KEY = "fdrl-local-state"
ROUND_KEY = "fdrl-local-round"


def client_context(message: Message, context: Context,
                   server_paths: bool = False) -> tuple[Config, RunLayout, str, Member, int]:
    """The server's config, this node's run directory, the method, this client (and pretraining seed) and round.

    The run directory comes from this node's own config (``run-dir``); only with ``server_paths``
    (the simulation engine) may the server's ``run-dir`` stand in for a missing one.
    """
    cfg = message.content["config"]
    if "config-toml" not in cfg or "method" not in cfg:
        raise FederationError("the server's message carries no fdrl config; run the fdrl ServerApp "
                              "(fdrl.federation.flower.server_app:server_app) with this ClientApp")
    run_dir = context.node_config.get("run-dir") or (cfg.get("run-dir") if server_paths else None)
    if not run_dir:
        raise FederationError("this SuperNode has no run-dir in its node config, and a client never uses a path "
                              "the server sends; restart it with --node-config \"partition-id=I num-partitions=N "
                              "run-dir='/path/to/client/run'\" (see docs/deployment.md)")
    config = load_config(text=str(cfg["config-toml"]))
    method = str(cfg["method"])
    partition = int(context.node_config["partition-id"])
    clients = client_ids(config, method)
    if not 0 <= partition < len(clients):
        raise FederationError(f"node partition-id {partition} has no client: {method} has {len(clients)} "
                              f"(set --node-config partition-id=0..{len(clients) - 1})")
    member = Member(int(cfg.get("fdrl-seed", 0)), clients[partition])
    return config, RunLayout(Path(str(run_dir))), method, member, int(cfg.get("fdrl-round", 0))


_DATA_CACHE: dict[tuple[str, str, str], Any] = {}


def _client_data(config: Config, layout: RunLayout, method: str, client: str) -> ClientData:
    """This client's data, read once per process (a simulation actor serves many rounds)."""
    key = (str(layout.root), method, client)
    if key not in _DATA_CACHE:
        _DATA_CACHE[key] = load_client(config, layout, method, client)
    return _DATA_CACHE[key]


def client_checkpoint(layout: RunLayout, method: str, member: Member, round_number: int) -> Path:
    return layout.pretraining(method, member.seed) / "clients" / member.client / f"round_{round_number:04d}.npz"


def _state_keys(member: Member) -> tuple[str, str]:
    """This client's ``context.state`` keys for its pretraining seed (a node serves every seed in turn)."""
    return f"{STATE_KEY}-seed{member.seed}", f"{ROUND_KEY}-seed{member.seed}"


def _load_local_state(context: Context, layout: RunLayout, method: str, member: Member, round_number: int):
    """This client's latest state from before round ``round_number``, or None if it has none yet.

    ``context.state`` holds it while the run lives; after a restart it comes from the client's own
    checkpoint files. A client whose round failed keeps its older state, as in the embedded runner.
    """
    state_key, round_key = _state_keys(member)
    if state_key in context.state:
        saved = int(context.state[round_key]["round"])
        if saved < round_number:
            return from_record(context.state[state_key])
    directory = client_checkpoint(layout, method, member, 0).parent
    done = sorted(r for r in (_round_of(p) for p in directory.glob("round_*.npz")) if r < round_number)
    return load_arrays(client_checkpoint(layout, method, member, done[-1])) if done else None


def _round_of(path: Path) -> int:
    return int(path.stem.split("_")[1])


def _save_local_state(context: Context, layout: RunLayout, method: str, member: Member, round_number: int,
                      state: dict[str, np.ndarray]) -> None:
    state_key, round_key = _state_keys(member)
    context.state[state_key] = to_record(state)
    context.state[round_key] = ConfigRecord({"round": round_number})
    path = client_checkpoint(layout, method, member, round_number)
    save_arrays(path, state)
    for old in path.parent.glob("round_*.npz"):
        if _round_of(old) < round_number - 1:
            old.unlink(missing_ok=True)


def local_round(message: Message, context: Context, server_paths: bool = False) -> Message:
    """One round of local training of this client (``client.client_round`` on a stack of one)."""
    config, layout, method, member, round_number = client_context(message, context, server_paths)
    device = client_device(config)  # (cuda on a node without a GPU: one ConfigError before any data is read)
    _set_threads(config)
    stack = create_stack(config, [member.seed], device, use_compiled_step(config, "flower"))
    state = _load_local_state(context, layout, method, member, round_number)
    if state is not None:
        stack.load_state_arrays(0, state)
    global_params = {member.seed: from_record(message.content["arrays"])}
    data = _client_data(config, layout, method, member.client)
    try:
        (reply,) = client_round(stack, [member], [data], global_params, round_number, config)
    except NonFiniteError as exc:  # the server stops the run; this client's state stays at the last round
        return Message(divergence_to_records(member.client, exc), reply_to=message)
    _save_local_state(context, layout, method, member, round_number, to_numpy(stack.state_arrays(0)))
    return Message(reply_to_records(reply, int(context.node_config["partition-id"])), reply_to=message)


def export(message: Message, context: Context, server_paths: bool = False) -> Message:
    """After the last round: eq 14 with the received global encoder, the final F_phi fit, the encoder file."""
    config, layout, method, member, round_number = client_context(message, context, server_paths)
    stack = create_stack(config, [member.seed], client_device(config))
    state = _load_local_state(context, layout, method, member, round_number)
    if state is None:
        raise FederationError(f"client {member.client} has no local state to export; no round ran")
    stack.load_state_arrays(0, state)
    path = encoder_path(layout, method, member.client, member.seed)
    data = _client_data(config, layout, method, member.client)
    (fit,) = finish_clients(stack, [member], [data], [path], {member.seed: from_record(message.content["arrays"])},
                            config)
    publish_encoders(config, layout, method, member.seed)
    return Message(export_reply(member.client, str(path), fit), reply_to=message)


def client_device(config: Config) -> str:
    """The torch device this node trains on: ``run.device`` resolved here (``auto`` = cuda if this node, or the GPU
    share Ray gave this simulation actor, has one); ``cuda`` on a node without a GPU is the one-line ``ConfigError``."""
    return str(resolve_device(config.run.device))


def _set_threads(config: Config) -> None:
    import torch

    if config.run.torch_threads > 0:
        torch.set_num_threads(config.run.torch_threads)


def make_client_app(simulation: bool = False) -> ClientApp:
    """The fdrl ``ClientApp``; ``simulation`` lets it fall back to the server's run directory."""
    app = ClientApp()

    @app.train()
    def train_handler(message: Message, context: Context) -> Message:
        return local_round(message, context, simulation)

    @app.query("export")
    def export_handler(message: Message, context: Context) -> Message:
        return export(message, context, simulation)

    return app


app = make_client_app()
"""The ``ClientApp`` named in ``[tool.flwr.app.components]`` (deployment: ``run-dir`` from the node config)."""

simulation_app = make_client_app(simulation=True)
"""The ``ClientApp`` of ``run_simulation`` (one trusted process tree: the server's run directory)."""
