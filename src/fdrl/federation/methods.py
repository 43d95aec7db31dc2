"""Who the clients of a pretraining method are, what data each holds, where its encoders go.

``fdrl`` and ``fedavg`` have one client per task (client id = task name, config order). The
``centralized`` baseline has one client, ``pooled``, holding every task's data; its single encoder
file is then copied to every task's path, so every task's agents get the same pooled encoder.
"""

from __future__ import annotations

from pathlib import Path

from fdrl.config import PRETRAIN_METHODS, Config, check_method
from fdrl.data import ClientData, load_client_data
from fdrl.federation.client import pooled_data
from fdrl.federation.protocol import POOLED_CLIENT, Member
from fdrl.io import write_bytes
from fdrl.layout import RunLayout


def client_ids(config: Config, method: str) -> list[str]:
    """The client ids of ``method`` in the order every round log and weight vector uses."""
    check_method(method, PRETRAIN_METHODS, "pretraining")
    return [POOLED_CLIENT] if method == "centralized" else list(config.run.tasks)


def members(config: Config, method: str, seeds: list[int]) -> list[Member]:
    """Every (pretraining seed, client) of ``method`` for ``seeds``, seed-major (the order of a stack's rows)."""
    return [Member(k, c) for k in seeds for c in client_ids(config, method)]


def load_client(config: Config, layout: RunLayout, method: str, client: str) -> ClientData:
    """One client's offline data: its own task's dataset, or every task's for the pooled client."""
    if client == POOLED_CLIENT and method == "centralized":
        return pooled_data([load_client_data(layout.dataset(t), t) for t in config.run.tasks])
    return load_client_data(layout.dataset(client), client)


def summary_dim(config: Config) -> int:
    """Length m of a Gram fingerprint: the upper triangle of a D x D matrix, D (D + 1) / 2."""
    d = config.representation.latent_dim
    return d * (d + 1) // 2


def encoder_path(layout: RunLayout, method: str, client: str, seed: int) -> Path:
    """Where ``client`` of pretraining seed ``seed`` writes its final encoder file (the pooled one beside the
    per-task files)."""
    if client == POOLED_CLIENT:
        return layout.pretraining(method, seed) / "pooled.safetensors"
    return layout.encoder(method, client, seed)


def encoder_paths(layout: RunLayout, method: str, group: list[Member]) -> list[Path]:
    return [encoder_path(layout, method, m.client, m.seed) for m in group]


def publish_encoders(config: Config, layout: RunLayout, method: str, seed: int) -> None:
    """Centralized: copy seed ``seed``'s pooled encoder file to every task's encoder path (atomically)."""
    if method != "centralized":
        return
    data = encoder_path(layout, method, POOLED_CLIENT, seed).read_bytes()
    for task in config.run.tasks:
        write_bytes(layout.encoder(method, task, seed), data)
