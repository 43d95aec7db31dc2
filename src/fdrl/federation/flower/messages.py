"""What fdrl's Flower messages carry: our arrays and replies as Flower records, and back.

A train message carries the global arrays (``arrays``) and a ``config`` record: the resolved config
(``config-toml``), the method, the server's ``run-dir``, the pretraining seed (``fdrl-seed``) and the
round (``fdrl-round``). A train reply carries the shared arrays, the metrics (summary, losses per
epoch, held-out diagnostics) and the client id; a client whose loss became NaN or inf replies with the
numbers of that failure instead (``divergence_to_records``). An ``EXPORT`` query after the last round
asks each client to write its encoder file.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from flwr.app import Array, ArrayRecord, ConfigRecord, MetricRecord, RecordDict

from fdrl.config import Config, to_toml
from fdrl.errors import NonFiniteError
from fdrl.federation.protocol import ClientReply
from fdrl.layout import RunLayout

EXPORT = "query.export"
"""The message type that asks a client for its encoder file (eq 14 applied) after the last round."""


def to_record(arrays: Mapping[str, np.ndarray]) -> ArrayRecord:
    return ArrayRecord({k: Array(np.ascontiguousarray(v)) for k, v in arrays.items()})


def from_record(record: ArrayRecord) -> dict[str, np.ndarray]:
    return {k: record[k].numpy() for k in record}


def train_config(config: Config, layout: RunLayout, method: str, seed: int) -> ConfigRecord:
    """The ``config`` record of pretraining seed ``seed``'s messages (the strategy adds ``fdrl-round``)."""
    return ConfigRecord({"config-toml": to_toml(config), "method": method, "run-dir": str(layout.root.resolve()),
                         "fdrl-seed": seed})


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


def divergence_to_records(client: str, exc: NonFiniteError) -> RecordDict:
    """A client's reply when its loss became NaN or inf: which loss, its value, the epoch (no arrays)."""
    return RecordDict({"info": ConfigRecord({"client": client, "diverged": exc.what[:100], "value": str(exc.value),
                                             "epoch": int(exc.epoch)})})


def records_to_divergence(content: RecordDict) -> tuple[str, str, float, int] | None:
    """(client, loss name, value, epoch) of a divergence reply, None for any other reply."""
    info = content.config_records.get("info")
    if info is None or "diverged" not in info:
        return None
    what = " ".join(str(info["diverged"]).split())[:100]
    return str(info["client"]), what, float(str(info.get("value", "nan"))), int(info.get("epoch", -1))


def export_reply(client: str, path: str, fit: Mapping[str, Mapping[str, float]]) -> RecordDict:
    """A client's reply to ``EXPORT``: its encoder file and the final F_phi fit's ``before``/``after`` diagnostics."""
    metrics = {f"{when}.{k}": float(v) for when, diag in fit.items() for k, v in diag.items()}
    return RecordDict({"info": ConfigRecord({"client": client, "path": path}), "metrics": MetricRecord(metrics)})


def fit_from_metrics(metrics: MetricRecord) -> dict[str, dict[str, float]]:
    """The export reply's ``before.<key>``/``after.<key>`` metrics as ``{"before": {...}, "after": {...}}``."""
    out: dict[str, dict[str, float]] = {"before": {}, "after": {}}
    for key in metrics:
        when, _, name = key.partition(".")
        out[when][name] = float(metrics[key])
    return out
