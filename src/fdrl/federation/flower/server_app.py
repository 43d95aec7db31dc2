"""fdrl's ``ServerApp``: Flower's ``FedAvg`` with our server round, every pretraining seed in turn.

``FdrlStrategy`` overrides ``aggregate_train`` with ``strategies.server_round`` (the same function the
embedded runner calls) and writes the round logs and the resume checkpoint. Replies are matched to
clients by the client id they carry (node ids are random), so the order is the config order whatever
order they arrive in. Every node is sampled every round. The server sends the resolved config (TOML
text) in every train message, so all clients train with the server's hyperparameters.

A client whose loss became NaN or inf stops the run with ``protocol.divergence_error``, as in the
embedded engine; a client that raises or times out is excluded from the round and logged.
"""

from __future__ import annotations

import shlex
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from flwr.app import ArrayRecord, ConfigRecord, Context, Message, MetricRecord, RecordDict
from flwr.serverapp import Grid, ServerApp
from flwr.serverapp.strategy import FedAvg

from fdrl.config import PRETRAIN_METHODS, Config, load_config
from fdrl.errors import ConfigError, FederationError
from fdrl.federation import strategies
from fdrl.federation.client import initial_global
from fdrl.federation.flower.messages import (
    EXPORT,
    fit_from_metrics,
    records_to_divergence,
    records_to_reply,
    to_record,
    train_config,
)
from fdrl.federation.methods import client_ids, summary_dim
from fdrl.federation.protocol import divergence_error
from fdrl.federation.records import ServerState, load_state, save_state, write_round
from fdrl.federation.validation import ReplySpec
from fdrl.io import write_json
from fdrl.layout import RunLayout, pretrain_seeds
from fdrl.progress import NULL_PROGRESS, Progress


class FdrlStrategy(FedAvg):
    """FedAvg with our server round: every node sampled, replies validated, eq 9-13, logs on disk."""

    def __init__(self, config: Config, layout: RunLayout, method: str, start_round: int,
                 global_params: dict[str, np.ndarray], progress: Progress = NULL_PROGRESS, seed: int = 0) -> None:
        self.clients = client_ids(config, method)
        n = len(self.clients)
        super().__init__(fraction_train=1.0, fraction_evaluate=0.0, min_train_nodes=n, min_available_nodes=n)
        self.config, self.layout, self.method, self.seed = config, layout, method, seed
        self.start_round = start_round
        self.global_params = global_params
        self.spec = ReplySpec.from_params(global_params, summary_dim(config), config.federation.update_norm_bound)
        self.progress = progress
        self.node_clients: dict[int, str] = {}

    def fdrl_round(self, server_round: int) -> int:
        """Flower counts the rounds of this run from 1; ours continue after the last completed one."""
        return self.start_round + server_round

    def configure_train(self, server_round: int, arrays: ArrayRecord, config: ConfigRecord,
                        grid: Grid) -> Iterable[Message]:
        config = ConfigRecord(dict(config))
        config["fdrl-round"] = self.fdrl_round(server_round)
        config["fdrl-seed"] = self.seed
        return super().configure_train(server_round, arrays, config, grid)

    def aggregate_train(self, server_round: int,
                        replies: Iterable[Message]) -> tuple[ArrayRecord | None, MetricRecord | None]:
        round_number = self.fdrl_round(server_round)
        parsed, failures, unattributed, diverged = [], {}, {}, {}
        for message in replies:
            node = message.metadata.src_node_id
            if message.has_error():
                reason = f"error reply: {message.error.reason.strip().splitlines()[-1][:300]}"
                if node in self.node_clients:
                    failures[self.node_clients[node]] = reason
                else:
                    unattributed[f"node {node}"] = reason
                continue
            try:
                divergence = records_to_divergence(message.content)
                if divergence is not None:
                    diverged[divergence[0]] = divergence
                    continue
                reply = records_to_reply(message.content)
            except (KeyError, TypeError, ValueError) as exc:
                unattributed[f"node {node}"] = f"malformed reply ({type(exc).__name__})"
                continue
            self.node_clients[node] = reply.client
            parsed.append(reply)
        first = next((diverged[c] for c in self.clients if c in diverged), None)
        if first is not None:  # a numerical failure stops the run (embedded engine: the same error)
            client, what, value, epoch = first
            raise divergence_error(self.method, client, round_number, what, value, epoch, self.seed)
        outcome = strategies.server_round(self.method, round_number, self.clients, parsed, failures,
                                          self.global_params, self.spec, self.config.federation)
        outcome.log["excluded"] |= unattributed
        outcome.log["seed"] = self.seed
        self.global_params = outcome.global_params
        write_round(self.layout, self.method, outcome.log, self.seed)
        save_state(self.layout, self.method, ServerState(round_number, self.global_params), self.seed)
        self.progress.advance(f"pretrain {self.method}")
        return to_record(self.global_params), MetricRecord({"effective-clients": outcome.log["effective_clients"]})


def serve(grid: Grid, config: Config, layout: RunLayout, method: str, progress: Progress = NULL_PROGRESS) -> None:
    """The server's whole run: every pretraining seed in turn (``serve_seed``)."""
    seeds = pretrain_seeds(config)
    progress.start(f"pretrain {method}", config.federation.rounds * len(seeds))
    for seed in seeds:
        serve_seed(grid, config, layout, method, seed, progress)


def serve_seed(grid: Grid, config: Config, layout: RunLayout, method: str, seed: int,
               progress: Progress = NULL_PROGRESS) -> None:
    """Pretraining seed ``seed``: its resume point, the remaining rounds, then the clients' encoder export
    and ``final_fit.json``."""
    state = load_state(layout, method, seed)
    # theta^0 on the CPU whatever run.device: ClientStack.create draws it there on any device, so the server (which
    # trains nothing) needs no GPU and sends what the embedded engine's theta^0 on any device holds
    start_round, global_params = ((0, initial_global(config, "cpu", seed)) if state is None
                                  else (state.round, state.global_params))
    rounds = config.federation.rounds
    progress.advance(f"pretrain {method}", start_round)
    strategy = FdrlStrategy(config, layout, method, start_round, global_params, progress, seed)
    train_record = train_config(config, layout, method, seed)
    if start_round < rounds:
        strategy.start(grid, to_record(global_params), num_rounds=rounds - start_round,
                       timeout=config.federation.client_timeout_s, train_config=train_record)
    export_config = ConfigRecord(dict(train_record))
    export_config["fdrl-round"] = rounds + 1
    record = RecordDict({"arrays": to_record(strategy.global_params), "config": export_config})
    nodes = list(grid.get_node_ids())
    messages = [Message(RecordDict(dict(record)), node, EXPORT) for node in nodes]
    replies = [m for m in grid.send_and_receive(messages, timeout=config.federation.client_timeout_s)
               if not m.has_error()]
    fits = {str(m.content["info"]["client"]): fit_from_metrics(m.content["metrics"]) for m in replies}
    missing = sorted(set(strategy.clients) - set(fits))
    if missing:
        raise FederationError(f"clients {', '.join(missing)} did not write their encoder files after round {rounds} "
                              f"of pretraining seed {seed}; the global model is saved in "
                              f"{layout.pretraining(method, seed)}, rerun to retry the export")
    write_json(layout.final_fit(method, seed), {"epochs": config.representation.final_dynamics_epochs,
                                               "clients": {c: fits[c] for c in strategy.clients}})


def read_run_config(run_config: dict) -> tuple[RunLayout, str]:
    """The run directory and method of ``flwr run``'s run config (``run-dir``, ``method``), each checked: a
    one-line ``ConfigError`` naming the key and the fix (``--run-config "run-dir='RUN' method='fdrl'"``)."""
    run_dir, method = run_config.get("run-dir", "runs/default"), run_config.get("method", "fdrl")
    if not isinstance(run_dir, str) or not run_dir.strip():
        raise ConfigError(f"--run-config run-dir = {run_dir!r} is not a path; pass --run-config \"run-dir='RUN_DIR'\" "
                          f"(a quoted TOML string: a run directory made by `fdrl pretrain` or `fdrl run`)")
    if not isinstance(method, str) or method not in PRETRAIN_METHODS:
        raise ConfigError(f"--run-config method = {method!r} has no pretraining stage; pass --run-config "
                          f"\"method='M'\" with M one of {', '.join(PRETRAIN_METHODS)}")
    layout = RunLayout(Path(run_dir))
    if not layout.config.is_file():
        shown = shlex.quote(run_dir) if run_dir.isprintable() else "<that path>"
        raise ConfigError(f"--run-config run-dir = {run_dir!r} is not a run directory (no config.toml there); create "
                          f"it with `fdrl collect --out {shown}` on the server or fix run-dir")
    return layout, method


def make_server_app(config: Config | None = None, layout: RunLayout | None = None, method: str | None = None,
                    progress: Progress = NULL_PROGRESS, errors: list[BaseException] | None = None) -> ServerApp:
    """The fdrl ``ServerApp``; without ``config`` it reads ``run-dir`` and ``method`` from the run config.

    ``errors``, if given, receives the exception that stopped the run (Flower's simulation engine logs a
    ServerApp's exception instead of raising it; ``run_simulation`` re-raises it from there).
    """
    server = ServerApp()

    @server.main()
    def main(grid: Grid, context: Context) -> None:
        try:
            if config is None:
                run_layout, run_method = read_run_config(context.run_config)
                serve(grid, load_config(file=run_layout.config), run_layout, run_method, progress)
            else:
                serve(grid, config, layout, method, progress)
        except Exception as exc:
            if errors is not None:
                errors.append(exc)
            raise

    return server


server_app = make_server_app()
"""The ``ServerApp`` named in ``[tool.flwr.app.components]`` (for ``flwr run`` against a SuperLink)."""
