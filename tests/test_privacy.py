"""What a client sends in a real Flower round, and what the server does with poisoned replies.

One Flower simulation (2 clients, 2 rounds, the real fdrl ``ClientApp`` and ``ServerApp``) runs
with a Flower *mod* around the real ClientApp. The mod sits where Flower hands the reply to the
transport, so it sees exactly what leaves the client. It records every outgoing message to disk
and, to play a malicious or broken client, poisons two replies on their way out:

- round 1: client 1's encoder arrays are set to NaN,
- round 2: client 0's first encoder array gets an extra row (wrong shape).

The tests then assert (a) every message holds only the shared encoder arrays, the fingerprint
summary, per-epoch loss scalars and the client's id, nothing shaped like data or like a policy,
and (b) each poisoned reply was excluded from its round, with the reason logged, while the round
went on with the other client, whose arrays became the global ones bit for bit.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from fdrl.config import load_config
from fdrl.io import load_arrays, read_json
from fdrl.pipeline import prepare_run_dir

from .flower_faults import wrapped_client_app

TASKS = ["reach-v3", "drawer-close-v3"]
POISON = {(1, 1): "nan", (0, 2): "shape"}  # (partition id, round) -> how the reply is damaged


def spy_client_app(record_dir: Path, poison: dict[tuple[int, int], str]):
    """The real fdrl ClientApp wrapped in a mod that records (and possibly poisons) each reply.

    Built inside a function so that Ray pickles the mod by value into its worker processes.
    """
    from flwr.app import Array, Message

    from fdrl.io import save_arrays, write_json

    def record_and_poison(message: Message, context, call_next) -> Message:
        reply = call_next(message, context)
        partition = int(context.node_config["partition-id"])
        round_number = int(message.content["config"]["fdrl-round"])
        kind = poison.get((partition, round_number)) if message.metadata.message_type == "train" else None
        if kind is not None:
            arrays = reply.content["arrays"]
            name = sorted(arrays.keys())[0]
            value = arrays[name].numpy()
            bad = np.full_like(value, np.nan) if kind == "nan" else np.concatenate([value, value[:1]])
            arrays[name] = Array(bad)
        stem = f"{message.metadata.message_type.replace('.', '-')}-p{partition}-r{round_number}"
        content = reply.content
        sent = content.array_records.get("arrays")
        save_arrays(record_dir / f"{stem}.npz", {k: v.numpy() for k, v in sent.items()} if sent else {})
        write_json(record_dir / f"{stem}.json", {
            "poisoned": kind,
            "record_dict_keys": sorted(content.keys()),
            "array_records": {k: sorted(r.keys()) for k, r in content.array_records.items()},
            "metric_records": {k: dict(r) for k, r in content.metric_records.items()},
            "config_records": {k: dict(r) for k, r in content.config_records.items()},
        })
        return reply

    return wrapped_client_app(record_and_poison)


@pytest.fixture(scope="module")
def flower_run(small_datasets, tmp_path_factory):
    """The recorded, poisoned 2-round Flower simulation (run once for the tests of this module)."""
    import torch

    from fdrl.federation.flower.simulation import run_simulation

    torch.set_num_threads(1)
    source, _ = small_datasets
    root = tmp_path_factory.mktemp("privacy")
    config = load_config("smoke", [f"run.tasks={','.join(TASKS)}", "federation.engine=flower", "federation.rounds=2"])
    layout = prepare_run_dir(config, root / "run")
    for task in TASKS:
        shutil.copytree(source.dataset(task), layout.dataset(task))
    record_dir = root / "sent"
    run_simulation(config, layout, "fdrl", client_app=spy_client_app(record_dir, POISON))
    return config, layout, record_dir


def sent_messages(record_dir: Path, kind: str) -> dict[str, tuple[dict, dict[str, np.ndarray]]]:
    return {p.stem: (read_json(p), load_arrays(p.with_suffix(".npz")))
            for p in sorted(record_dir.glob(f"{kind}-*.json"))}


@pytest.mark.slow
def test_client_sends_only_the_shared_encoder_and_the_fingerprint(flower_run):
    from fdrl.federation.client import initial_global

    config, _, record_dir = flower_run
    shared = initial_global(config)  # the arrays the clients are meant to share (E_theta only)
    assert shared and all(name.startswith("encoder.") for name in shared)
    dim = config.representation.latent_dim
    train = sent_messages(record_dir, "train")
    assert sorted(train) == ["train-p0-r1", "train-p0-r2", "train-p1-r1", "train-p1-r2"]
    for stem, (meta, arrays) in train.items():
        assert meta["record_dict_keys"] == ["arrays", "info", "metrics"], stem
        assert meta["array_records"] == {"arrays": sorted(shared)}, stem
        metrics = meta["metric_records"]["metrics"]
        losses = {k for k in metrics if k.startswith("loss.")}
        diagnostics = {k for k in metrics if k.startswith("diag.")}  # five held-out scalars, one float each
        assert diagnostics == {f"diag.{k}" for k in ("val_dynamics", "val_trivial_dynamics", "val_mse_ratio",
                                                     "val_wrong_action_accuracy", "val_z_std")}, stem
        assert all(isinstance(metrics[k], float) for k in diagnostics), stem
        assert set(metrics) - losses - diagnostics == {"num-examples", "partition-id", "summary"}, stem
        assert len(metrics["summary"]) == dim * (dim + 1) // 2  # the Gram upper triangle, nothing per sample
        assert all(len(metrics[k]) == config.representation.local_epochs for k in losses)  # one scalar per epoch
        assert meta["config_records"] == {"info": {"client": TASKS[int(stem[7])]}}, stem
        if meta["poisoned"] is None:  # honest replies: exactly the encoder's shapes and dtypes
            assert {k: (v.shape, v.dtype) for k, v in arrays.items()} == {
                k: (v.shape, v.dtype) for k, v in shared.items()}, stem
    export = sent_messages(record_dir, "query-export")
    assert sorted(export) == ["query-export-p0-r3", "query-export-p1-r3"]
    for meta, arrays in export.values():
        assert meta["record_dict_keys"] == ["info", "metrics"] and not arrays
        assert set(meta["config_records"]["info"]) == {"client", "path"}
        fit = meta["metric_records"]["metrics"]  # held-out F_phi diagnostics before/after the final fit: 10 floats
        assert sorted(fit) == sorted(f"{when}.{k}" for when in ("before", "after") for k in (
            "val_dynamics", "val_trivial_dynamics", "val_mse_ratio", "val_wrong_action_accuracy", "val_z_std"))
        assert all(isinstance(v, float) for v in fit.values())


@pytest.mark.slow
def test_nothing_sent_is_shaped_or_valued_like_data(flower_run, small_datasets):
    """The scalar count per reply is fixed by the model, not by the data, and no data row appears in it."""
    from fdrl.data import load_client_data

    config, layout, record_dir = flower_run
    for stem, (meta, arrays) in sent_messages(record_dir, "train").items():
        if meta["poisoned"]:
            continue
        metrics = meta["metric_records"]["metrics"]
        sent = np.concatenate([a.ravel().astype(np.float64) for a in arrays.values()] + [
            np.ravel(np.asarray(v, dtype=np.float64)) for v in metrics.values()])
        data = load_client_data(layout.dataset(TASKS[int(stem[7])]), TASKS[int(stem[7])])
        from fdrl.federation.client import initial_global

        model = sum(a.size for a in initial_global(config).values())
        scalars = (2 + len(metrics["summary"]) + sum(len(v) for k, v in metrics.items() if k.startswith("loss."))
                   + sum(1 for k in metrics if k.startswith("diag.")))
        assert sent.size == model + scalars  # fixed by the model and the epochs, whatever the data size
        values = set(sent.astype(np.float32).tolist())
        for table in (data.train.observations[:50], data.train.actions[:50]):
            for row in table:
                informative = [float(x) for x in row if x not in (0.0, 1.0, -1.0)]
                assert len(informative) < 2 or not all(x in values for x in informative), f"{stem} carries a data row"


@pytest.mark.slow
def test_poisoned_replies_are_excluded_while_the_round_goes_on(flower_run):
    config, layout, record_dir = flower_run
    first = read_json(layout.rounds("fdrl") / "round_0001.json")
    second = read_json(layout.rounds("fdrl") / "round_0002.json")
    assert first["participants"] == [TASKS[0]] and first["weights"] == [1.0, 0.0]
    assert "NaN" in first["excluded"][TASKS[1]]
    assert second["participants"] == [TASKS[1]] and second["weights"] == [0.0, 1.0]
    assert "shape" in second["excluded"][TASKS[0]]
    # the single valid reply of round 2 is the new global encoder, bit for bit; nothing of the bad one
    _, honest = sent_messages(record_dir, "train")["train-p1-r2"]
    state = load_arrays(layout.pretraining("fdrl") / "state.npz")
    for name, value in honest.items():
        np.testing.assert_array_equal(state[f"global::{name}"], value)
    assert all(np.isfinite(v).all() for k, v in state.items() if k.startswith("global::"))
    assert all(layout.encoder("fdrl", t).is_file() for t in TASKS)
