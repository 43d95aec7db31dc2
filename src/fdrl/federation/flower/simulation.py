"""fdrl's server and clients in Flower's simulation engine (Ray): one virtual SuperNode per client.

Each virtual client asks Ray for ``federation.client_cpus`` CPUs and, where the clients train on cuda
(``run.device``), a share of a GPU (``federation.client_gpus``; auto: all clients of a round on the machine's GPUs
at once, ``client_gpu_share``). The Ray started here holds this machine's GPUs.
"""

from __future__ import annotations

import logging
import math
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

from flwr.clientapp import ClientApp

from fdrl.config import Config
from fdrl.devices import resolve_device
from fdrl.errors import FederationError
from fdrl.federation.flower.client_app import simulation_app
from fdrl.federation.flower.server_app import make_server_app
from fdrl.federation.methods import client_ids, encoder_path
from fdrl.federation.records import load_state
from fdrl.io import environment
from fdrl.layout import RunLayout, pretrain_seeds
from fdrl.progress import NULL_PROGRESS, Progress


@contextmanager
def flower_environment(directory: Path):
    """Flower and Ray state in ``directory``: no telemetry, no runtime installs, no writes to ~/.flwr."""
    keys = {"FLWR_HOME": str(directory / "flwr"), "FLWR_TELEMETRY_ENABLED": "0",
            "FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION": "1", "RAY_TMPDIR": str(directory),
            "RAY_DEDUP_LOGS": "0", "RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO": "0"}
    flwr_logger = logging.getLogger("flwr")
    level = flwr_logger.level
    flwr_logger.setLevel(logging.ERROR)  # the CLI prints; Flower's INFO/WARNING lines would interleave
    try:
        with environment(keys):
            yield
    finally:
        flwr_logger.setLevel(level)


def run_simulation(config: Config, layout: RunLayout, method: str, progress: Progress = NULL_PROGRESS,
                   client_app: ClientApp | None = None) -> None:
    """``method``'s rounds in Flower's simulation engine (Ray), one virtual SuperNode per client.

    ``client_app`` replaces fdrl's ``simulation_app`` (tests wrap it to record or inject faults).
    """
    import torch
    from flwr.simulation import run_simulation as flower_run_simulation

    n = len(client_ids(config, method))
    device = str(resolve_device(config.run.device))
    backend = backend_config(config, n, device, torch.cuda.device_count(), os.cpu_count() or 1)
    errors: list[BaseException] = []  # what stopped the ServerApp (the engine logs it instead of raising)
    server = make_server_app(config, layout, method, progress, errors)
    with tempfile.TemporaryDirectory(prefix="fdrl-ray-", dir="/tmp") as tmp, flower_environment(Path(tmp)):
        try:
            flower_run_simulation(server_app=server, client_app=client_app or simulation_app, num_supernodes=n,
                                  backend_config=backend)
        except Exception:
            if not errors:
                raise
        finally:
            _shutdown_ray()
    if errors:
        raise errors[0]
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


def client_gpu_share(clients: int, gpus: int) -> float:
    """The auto ``federation.client_gpus``: 1 / ceil(clients / gpus), rounded down to Ray's resource granularity
    (0.0001) so that ``clients`` such shares fit on ``gpus`` GPUs (7 on 1: 0.1428; 7 on 2: 0.25)."""
    return math.floor(10_000 / math.ceil(clients / gpus)) / 10_000


def backend_config(config: Config, clients: int, device: str, gpus: int, cores: int) -> dict:
    """Flower's backend config for ``clients`` virtual clients training on ``device`` on a machine of ``cores``
    CPUs and ``gpus`` GPUs: each client ``federation.client_cpus`` CPUs (at most ``cores``: more would hang Ray)
    and, on cuda, ``federation.client_gpus`` of a GPU (0 = ``client_gpu_share``); Ray's init gets the machine's
    CPUs and GPUs."""
    cpus = max(1, min(config.federation.client_cpus, cores))
    share = 0.0
    if device.startswith("cuda") and gpus > 0:
        share = config.federation.client_gpus or client_gpu_share(clients, gpus)
    return {"client_resources": {"num_cpus": cpus, "num_gpus": share},
            "init_args": {"num_cpus": cores, "num_gpus": gpus, "include_dashboard": False,
                          "logging_level": logging.ERROR, "log_to_driver": False}}


def _shutdown_ray() -> None:
    try:
        import ray

        if ray.is_initialized():
            ray.shutdown()
    except Exception:  # noqa: BLE001 - best effort cleanup
        pass
