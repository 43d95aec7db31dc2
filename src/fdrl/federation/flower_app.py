"""The same federated rounds on Flower 1.42 (Message API): a thin layer over our own functions.

- ``ClientApp`` (``app`` below, one per SuperNode = one client): converts the received records to
  arrays, calls ``client.client_round`` on a stack of one, keeps its local state in ``context.state``
  (and on its own disk, for resume) and replies with the shared arrays, the summary and the losses.
  A ``query.export`` message after the last round makes it write its encoder file (eq 14 applied).
- ``ServerApp`` (``server_app``): ``FdrlStrategy`` subclasses Flower's ``FedAvg`` and overrides
  ``aggregate_train`` with ``strategies.server_round``; it writes the round logs and the checkpoint.

Replies are matched to clients by the client id they carry (node ids are random), so the order is
the config order whatever order they arrive in. Every node is sampled every round. The server sends
the resolved config (TOML text) in every train message, so all clients train with the server's
hyperparameters. Node config: ``partition-id``, ``num-partitions`` and ``run-dir`` (the client's own
run directory holding ``data/<task>``). ``run-dir`` is required in deployment (``app``): a client
never reads or writes where the server tells it. Only the simulation engine's app
(``simulation_app``: server and clients are one trusted process tree) falls back to the server's.

A client whose loss becomes NaN or inf replies with the numbers of that failure instead of arrays;
the server then stops the run with ``client.divergence_error``, as the embedded engine does. A client
that raises or times out is excluded from the round and logged.
"""

from __future__ import annotations

import logging
import os
import tempfile
from collections.abc import Iterable, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from flwr.app import Array, ArrayRecord, ConfigRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp
from flwr.serverapp import Grid, ServerApp
from flwr.serverapp.strategy import FedAvg

from fdrl.config import Config, load_config, read_toml, to_toml
from fdrl.data import ClientData
from fdrl.errors import FederationError, NonFiniteError, check_finite
from fdrl.federation import strategies
from fdrl.federation.client import client_round, create_stack, finish_clients, initial_global, to_numpy
from fdrl.federation.methods import client_ids, encoder_path, load_client, publish_encoders, summary_dim
from fdrl.federation.protocol import ClientReply, Member, divergence_error, failed_epoch
from fdrl.federation.records import ServerState, load_state, save_state, write_round
from fdrl.federation.seeds import pretrain_seeds
from fdrl.federation.validation import ReplySpec
from fdrl.io import load_arrays, save_arrays, write_json
from fdrl.layout import RunLayout
from fdrl.progress import NULL_PROGRESS, Progress
from fdrl.representation.step import use_compiled_step

STATE_KEY = "fdrl-local-state"
ROUND_KEY = "fdrl-local-round"
EXPORT = "query.export"

# ----------------------------------------------------------------------------- record conversion


def to_record(arrays: Mapping[str, np.ndarray]) -> ArrayRecord:
    return ArrayRecord({k: Array(np.ascontiguousarray(v)) for k, v in arrays.items()})


def from_record(record: ArrayRecord) -> dict[str, np.ndarray]:
    return {k: record[k].numpy() for k in record}


def reply_to_records(reply: ClientReply, partition_id: int) -> RecordDict:
    """A ``ClientReply`` as Flower records: arrays, metrics (summary, losses per epoch, held-out diagnostics),
    the client id."""
    terms = sorted(reply.losses[0]) if reply.losses else []
    metrics: dict[str, Any] = {"num-examples": int(reply.num_examples), "partition-id": int(partition_id),
                               "summary": [float(x) for x in reply.summary]}
    metrics |= {f"loss.{t}": [float(epoch[t]) for epoch in reply.losses] for t in terms}
    metrics |= {f"diag.{k}": float(v) for k, v in reply.diagnostics.items()}
    return RecordDict({"arrays": to_record(reply.arrays), "metrics": MetricRecord(metrics),
                       "info": ConfigRecord({"client": reply.client})})


def records_to_reply(content: RecordDict) -> ClientReply:
    """The inverse of ``reply_to_records`` (malformed content raises KeyError/TypeError/ValueError)."""
    metrics = content["metrics"]
    terms = [k.removeprefix("loss.") for k in metrics if k.startswith("loss.")]
    epochs = len(metrics[f"loss.{terms[0]}"]) if terms else 0
    losses = [{t: float(metrics[f"loss.{t}"][e]) for t in terms} for e in range(epochs)]
    diagnostics = {k.removeprefix("diag."): float(metrics[k]) for k in metrics if k.startswith("diag.")}
    return ClientReply(str(content["info"]["client"]), from_record(content["arrays"]),
                       np.asarray(metrics["summary"], dtype=np.float64), losses, int(metrics["num-examples"]),
                       diagnostics)


# ----------------------------------------------------------------------------- client side


def _client_context(message: Message, context: Context,
                    server_paths: bool = False) -> tuple[Config, RunLayout, str, Member, int]:
    """The server's config, this node's run directory, the method, this client (and pretraining seed) and round.

    The run directory comes from this node's own config (``run-dir``); only with ``server_paths``
    (the simulation engine) may the server's ``run-dir`` stand in for a missing one.
    """
    cfg = message.content["config"]
    if "config-toml" not in cfg or "method" not in cfg:
        raise FederationError("the server's message carries no fdrl config; run the fdrl ServerApp "
                              "(fdrl.federation.flower_app:server_app) with this ClientApp")
    run_dir = context.node_config.get("run-dir") or (cfg.get("run-dir") if server_paths else None)
    if not run_dir:
        raise FederationError("this SuperNode has no run-dir in its node config, and a client never uses a path "
                              "the server sends; restart it with --node-config \"partition-id=I num-partitions=N "
                              "run-dir='/path/to/client/run'\" (see docs/deployment.md)")
    config = _config_from_text(str(cfg["config-toml"]))
    method = str(cfg["method"])
    partition = int(context.node_config["partition-id"])
    clients = client_ids(config, method)
    if not 0 <= partition < len(clients):
        raise FederationError(f"node partition-id {partition} has no client: {method} has {len(clients)} "
                              f"(set --node-config partition-id=0..{len(clients) - 1})")
    member = Member(int(cfg.get("fdrl-seed", 0)), clients[partition])
    return config, RunLayout(Path(str(run_dir))), method, member, int(cfg.get("fdrl-round", 0))


def _config_from_text(text: str) -> Config:
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as fh:
        fh.write(text)
    try:
        return load_config(file=Path(fh.name))
    finally:
        os.unlink(fh.name)


_DATA_CACHE: dict[tuple[str, str, str], Any] = {}


def _client_data(config: Config, layout: RunLayout, method: str, client: str) -> ClientData:
    """This client's data, read once per process (a simulation actor serves many rounds)."""
    key = (str(layout.root), method, client)
    if key not in _DATA_CACHE:
        _DATA_CACHE[key] = load_client(config, layout, method, client)
    return _DATA_CACHE[key]


def client_checkpoint(layout: RunLayout, method: str, member: Member, round_number: int) -> Path:
    return layout.pretrain(method, member.seed) / "clients" / member.client / f"round_{round_number:04d}.npz"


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


def divergence_to_records(client: str, exc: NonFiniteError) -> RecordDict:
    """A client's reply when its loss became NaN or inf: which loss, its value, the epoch (no arrays)."""
    return RecordDict({"info": ConfigRecord({"client": client, "diverged": exc.what[:100], "value": str(exc.value),
                                             "epoch": failed_epoch(exc)})})


def records_to_divergence(content: RecordDict) -> tuple[str, str, float, int] | None:
    """(client, loss name, value, epoch) of a divergence reply, None for any other reply."""
    info = content.config_records.get("info")
    if info is None or "diverged" not in info:
        return None
    what = " ".join(str(info["diverged"]).split())[:100]
    return str(info["client"]), what, float(str(info.get("value", "nan"))), int(info.get("epoch", -1))


def make_client_app(fail_at: Mapping[str, int] | None = None, diverge_at: Mapping[str, int] | None = None,
                    simulation: bool = False) -> ClientApp:
    """The fdrl ``ClientApp``; ``simulation`` lets it fall back to the server's run directory.

    For tests: ``fail_at`` (client -> round) makes that client raise in that round, ``diverge_at`` makes
    its loss NaN in that round (through the same check local training uses).
    """
    app = ClientApp()
    failures, divergences = dict(fail_at or {}), dict(diverge_at or {})

    @app.train()
    def train(message: Message, context: Context) -> Message:
        config, layout, method, member, round_number = _client_context(message, context, simulation)
        client = member.client
        if failures.get(client) == round_number:
            raise RuntimeError(f"injected failure of {client} in round {round_number}")
        _set_threads(config)
        stack = create_stack(config, [member.seed], "cpu", use_compiled_step(config, "flower"))
        state = _load_local_state(context, layout, method, member, round_number)
        if state is not None:
            stack.load_state_arrays(0, state)
        global_params = {member.seed: from_record(message.content["arrays"])}
        data = _client_data(config, layout, method, client)
        try:
            if divergences.get(client) == round_number:
                check_finite(float("nan"), what="representation loss state_total", where="client 0, epoch 0")
            (reply,) = client_round(stack, [member], [data], global_params, round_number, config)
        except NonFiniteError as exc:  # the server stops the run; this client's state stays at the last round
            return Message(divergence_to_records(client, exc), reply_to=message)
        _save_local_state(context, layout, method, member, round_number, to_numpy(stack.state_arrays(0)))
        return Message(reply_to_records(reply, int(context.node_config["partition-id"])), reply_to=message)

    @app.query("export")
    def export(message: Message, context: Context) -> Message:
        config, layout, method, member, round_number = _client_context(message, context, simulation)
        stack = create_stack(config, [member.seed], "cpu")
        state = _load_local_state(context, layout, method, member, round_number)
        if state is None:
            raise FederationError(f"client {member.client} has no local state to export; no round ran")
        stack.load_state_arrays(0, state)
        path = encoder_path(layout, method, member.client, member.seed)
        data = _client_data(config, layout, method, member.client)
        (fit,) = finish_clients(stack, [member], [data], [path], {member.seed: from_record(message.content["arrays"])},
                                config)
        publish_encoders(config, layout, method, member.seed)
        metrics = {f"{when}.{k}": float(v) for when, diag in fit.items() for k, v in diag.items()}
        return Message(RecordDict({"info": ConfigRecord({"client": member.client, "path": str(path)}),
                                   "metrics": MetricRecord(metrics)}), reply_to=message)

    return app


def _set_threads(config: Config) -> None:
    import torch

    if config.run.torch_threads > 0:
        torch.set_num_threads(config.run.torch_threads)


app = make_client_app()
"""The ``ClientApp`` named in ``[tool.flwr.app.components]`` (deployment: ``run-dir`` from the node config)."""

simulation_app = make_client_app(simulation=True)
"""The ``ClientApp`` of ``run_simulation`` (one trusted process tree: the server's run directory)."""


# ----------------------------------------------------------------------------- server side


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
        self.error: BaseException | None = None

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
            self.error = divergence_error(self.method, first[0], round_number, first[1], first[2], first[3],
                                          self.seed)
            raise self.error
        try:
            outcome = strategies.server_round(self.method, round_number, self.clients, parsed, failures,
                                              self.global_params, self.spec, self.config.federation)
        except FederationError as exc:
            self.error = exc
            raise
        outcome.log["excluded"] |= unattributed
        outcome.log["seed"] = self.seed
        self.global_params = outcome.global_params
        write_round(self.layout, self.method, outcome.log, self.seed)
        save_state(self.layout, self.method, ServerState(round_number, self.global_params), self.seed)
        self.progress.advance(f"pretrain {self.method}")
        return to_record(self.global_params), MetricRecord({"effective-clients": outcome.log["effective_clients"]})


def _train_config(config: Config, layout: RunLayout, method: str) -> ConfigRecord:
    return ConfigRecord({"config-toml": to_toml(config), "method": method, "run-dir": str(layout.root.resolve())})


def serve(grid: Grid, config: Config, layout: RunLayout, method: str, progress: Progress = NULL_PROGRESS) -> None:
    """The server's whole run: every pretraining seed in turn (resume point, remaining rounds, the clients'
    encoder export and ``final_fit.json``)."""
    seeds = pretrain_seeds(config)
    rounds = config.federation.rounds
    progress.start(f"pretrain {method}", rounds * len(seeds))
    for seed in seeds:
        serve_seed(grid, config, layout, method, seed, progress)


def serve_seed(grid: Grid, config: Config, layout: RunLayout, method: str, seed: int,
               progress: Progress = NULL_PROGRESS) -> None:
    """Pretraining seed ``seed``: its resume point, the remaining rounds, then the clients' encoder export."""
    state = load_state(layout, method, seed)
    start_round, global_params = ((0, initial_global(config, "cpu", seed)) if state is None
                                  else (state.round, state.global_params))
    rounds = config.federation.rounds
    progress.advance(f"pretrain {method}", start_round)
    strategy = FdrlStrategy(config, layout, method, start_round, global_params, progress, seed)
    train_config = _train_config(config, layout, method)
    train_config["fdrl-seed"] = seed
    if start_round < rounds:
        strategy.start(grid, to_record(global_params), num_rounds=rounds - start_round,
                       timeout=config.federation.client_timeout_s, train_config=train_config)
    export_config = ConfigRecord(dict(train_config))
    export_config["fdrl-round"] = rounds + 1
    record = RecordDict({"arrays": to_record(strategy.global_params), "config": export_config})
    nodes = list(grid.get_node_ids())
    messages = [Message(RecordDict(dict(record)), node, EXPORT) for node in nodes]
    replies = [m for m in grid.send_and_receive(messages, timeout=config.federation.client_timeout_s)
               if not m.has_error()]
    fits = {str(m.content["info"]["client"]): _fit_from_metrics(m.content["metrics"]) for m in replies}
    missing = sorted(set(strategy.clients) - set(fits))
    if missing:
        raise FederationError(f"clients {', '.join(missing)} did not write their encoder files after round {rounds} "
                              f"of pretraining seed {seed}; the global model is saved in "
                              f"{layout.pretrain(method, seed)}, rerun to retry the export")
    write_json(layout.final_fit(method, seed), {"epochs": config.representation.final_dynamics_epochs,
                                               "clients": {c: fits[c] for c in strategy.clients}})


def _fit_from_metrics(metrics: MetricRecord) -> dict[str, dict[str, float]]:
    """The export reply's ``before.<key>``/``after.<key>`` metrics as ``{"before": {...}, "after": {...}}``."""
    out: dict[str, dict[str, float]] = {"before": {}, "after": {}}
    for key in metrics:
        when, _, name = key.partition(".")
        out[when][name] = float(metrics[key])
    return out


def make_server_app(config: Config | None = None, layout: RunLayout | None = None, method: str | None = None,
                    progress: Progress = NULL_PROGRESS) -> ServerApp:
    """The fdrl ``ServerApp``; without arguments it reads ``run-dir`` and ``method`` from the run config."""
    server = ServerApp()
    server.errors = []  # type: ignore[attr-defined]  # what stopped the run, for run_simulation to re-raise

    @server.main()
    def main(grid: Grid, context: Context) -> None:
        try:
            if config is None:
                run_layout = RunLayout(Path(str(context.run_config.get("run-dir", "runs/default"))))
                read_toml(run_layout.config)
                serve(grid, load_config(file=run_layout.config), run_layout,
                      str(context.run_config.get("method", "fdrl")), progress)
            else:
                serve(grid, config, layout, method, progress)
        except Exception as exc:
            server.errors.append(exc)  # type: ignore[attr-defined]
            raise

    return server


server_app = make_server_app()
"""The ``ServerApp`` named in ``[tool.flwr.app.components]`` (for ``flwr run`` against a SuperLink)."""


# ----------------------------------------------------------------------------- simulation engine


@contextmanager
def flower_environment(directory: Path):
    """Flower and Ray state in ``directory``: no telemetry, no runtime installs, no writes to ~/.flwr."""
    keys = {"FLWR_HOME": str(directory / "flwr"), "FLWR_TELEMETRY_ENABLED": "0",
            "FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION": "1", "RAY_TMPDIR": str(directory),
            "RAY_DEDUP_LOGS": "0", "RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO": "0"}
    previous = {k: os.environ.get(k) for k in keys}
    os.environ.update(keys)
    flwr_logger = logging.getLogger("flwr")
    level = flwr_logger.level
    flwr_logger.setLevel(logging.ERROR)  # the CLI prints; Flower's INFO/WARNING lines would interleave
    try:
        yield
    finally:
        flwr_logger.setLevel(level)
        for k, v in previous.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def run_simulation(config: Config, layout: RunLayout, method: str, progress: Progress = NULL_PROGRESS,
                   client_app: ClientApp | None = None) -> None:
    """``method``'s rounds in Flower's simulation engine (Ray), one virtual SuperNode per client."""
    from flwr.simulation import run_simulation as flower_run_simulation

    n = len(client_ids(config, method))
    cpus = max(1, min(config.federation.client_cpus, os.cpu_count() or 1))
    server = make_server_app(config, layout, method, progress)
    backend = {"client_resources": {"num_cpus": cpus, "num_gpus": 0.0},
               "init_args": {"num_cpus": os.cpu_count() or 1, "num_gpus": 0, "include_dashboard": False,
                             "logging_level": logging.ERROR, "log_to_driver": False}}
    with tempfile.TemporaryDirectory(prefix="fdrl-ray-", dir="/tmp") as tmp, flower_environment(Path(tmp)):
        try:
            flower_run_simulation(server_app=server, client_app=client_app or simulation_app, num_supernodes=n,
                                  backend_config=backend)
        except Exception:
            if not server.errors:  # type: ignore[attr-defined]
                raise
        finally:
            _shutdown_ray()
    if server.errors:  # type: ignore[attr-defined]
        raise server.errors[0]  # type: ignore[attr-defined]
    for seed in pretrain_seeds(config):
        state = load_state(layout, method, seed)
        if state is None or state.round < config.federation.rounds:
            done = 0 if state is None else state.round
            raise FederationError(f"the Flower simulation of {method} stopped after round {done} of "
                                  f"{config.federation.rounds} (pretraining seed {seed}); see the log above, then "
                                  f"rerun to resume")
        if not all(encoder_path(layout, method, c, seed).is_file() for c in client_ids(config, method)):
            raise FederationError(f"the Flower simulation of {method} finished without every encoder file of "
                                  f"pretraining seed {seed}; rerun")


def _shutdown_ray() -> None:
    try:
        import ray

        if ray.is_initialized():
            ray.shutdown()
    except Exception:  # noqa: BLE001 - best effort cleanup
        pass
