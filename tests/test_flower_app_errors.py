"""The Flower app's error paths through its objects, with real Flower messages (no simulation needed):
a message without fdrl config, a partition-id without a client, a malformed reply to the strategy."""

from __future__ import annotations

import numpy as np
import pytest
from flwr.app import ConfigRecord, Context, Message, Metadata, MetricRecord, RecordDict

from fdrl.config import load_config, to_toml
from fdrl.errors import FederationError
from fdrl.federation.flower.client_app import client_context
from fdrl.federation.flower.messages import reply_to_records
from fdrl.federation.flower.server_app import FdrlStrategy
from fdrl.federation.protocol import ClientReply
from fdrl.io import read_json
from fdrl.layout import RunLayout

TASKS = ["reach-v3", "drawer-close-v3"]


def message(content: RecordDict, src_node_id: int = 0) -> Message:
    metadata = Metadata(run_id=1, message_id=f"m{src_node_id}", src_node_id=src_node_id, dst_node_id=0,
                        reply_to_message_id="", group_id="1", created_at=0.0, ttl=60.0, message_type="train")
    return Message(content, metadata=metadata)


def node(partition: int, run_dir) -> Context:
    return Context(run_id=1, node_id=1, node_config={"partition-id": partition, "num-partitions": 2,
                                                     "run-dir": str(run_dir)}, state=RecordDict(), run_config={})


def config():
    return load_config("smoke", [f"run.tasks={','.join(TASKS)}", "federation.rounds=1"])


def train_message(**extra) -> Message:
    return message(RecordDict({"config": ConfigRecord({"config-toml": to_toml(config()), "method": "fdrl",
                                                       "fdrl-round": 1, **extra})}))


def test_a_message_without_fdrl_config_names_the_server_app_to_run(tmp_path):
    bare = message(RecordDict({"config": ConfigRecord({"lr": 0.1})}))  # e.g. Flower's own FedAvg ServerApp
    with pytest.raises(FederationError, match="carries no fdrl config") as info:
        client_context(bare, node(0, tmp_path))
    assert "fdrl.federation.flower.server_app:server_app" in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("partition", [2, -1])
def test_a_partition_id_without_a_client_names_the_valid_range(tmp_path, partition):
    with pytest.raises(FederationError) as info:
        client_context(train_message(), node(partition, tmp_path))
    assert str(info.value) == (f"node partition-id {partition} has no client: fdrl has 2 "
                               f"(set --node-config partition-id=0..1)")
    *_, member, round_number = client_context(train_message(), node(1, tmp_path))  # the valid one works
    assert (member.client, round_number) == (TASKS[1], 1)


def test_a_malformed_reply_is_excluded_by_node_and_the_round_goes_on(tmp_path):
    from fdrl.federation.client import initial_global
    from fdrl.federation.methods import summary_dim

    cfg = config()
    layout = RunLayout(tmp_path)
    global_params = initial_global(cfg, "cpu", 0)
    strategy = FdrlStrategy(cfg, layout, "fdrl", 0, global_params)
    moved = {k: v + np.float32(0.5) for k, v in global_params.items()}
    good = ClientReply(TASKS[0], moved, np.ones(summary_dim(cfg)), [{"total": 1.0}], 10)
    no_metrics = RecordDict({"info": ConfigRecord({"client": TASKS[1]})})
    bad_summary = reply_to_records(ClientReply(TASKS[1], moved, np.ones(summary_dim(cfg)), [], 10), 1)
    bad_summary["metrics"] = MetricRecord({"num-examples": 10, "partition-id": 1, "summary": [1.0, 2.0]})
    arrays, metrics = strategy.aggregate_train(1, [message(reply_to_records(good, 0), 11),
                                                   message(no_metrics, 12), message(bad_summary, 13)])
    log = read_json(layout.rounds("fdrl") / "round_0001.json")
    assert log["participants"] == [TASKS[0]]
    assert log["excluded"]["node 12"] == "malformed reply (KeyError)"
    assert "summary" in log["excluded"][TASKS[1]], log["excluded"]  # well-formed records, an invalid reply
    assert log["weights"][0] == pytest.approx(1.0) and metrics["effective-clients"] == pytest.approx(1.0)
    # the only valid reply is the new global model (eq 13 over one client)
    shared = [name for name in strategy.global_params if name.startswith("encoder.")]
    assert shared and arrays is not None
    for name in shared:
        np.testing.assert_array_equal(strategy.global_params[name], moved[name])
