"""The pretrain stage on real MetaWorld data: embedded runner, resume, faults, and Flower simulation parity."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from fdrl.config import load_config
from fdrl.errors import FederationError
from fdrl.federation.stage import pretrain_encoders
from fdrl.io import load_arrays, read_json
from fdrl.layout import RunLayout
from fdrl.pipeline import prepare_run_dir
from fdrl.progress import NullProgress

TASKS = ["reach-v3", "drawer-close-v3", "window-open-v3"]


@pytest.fixture(scope="module")
def data_dir(small_datasets, small_collect_cfg, tmp_path_factory) -> Path:
    """Datasets of three clients: the session's two plus window-open (same small collection settings)."""
    from fdrl.data import collect_client

    layout, _ = small_datasets
    root = tmp_path_factory.mktemp("fed-data")
    for task in TASKS[:2]:
        shutil.copytree(layout.dataset(task), root / task)
    collect_client(TASKS[2], small_collect_cfg, 0, root / TASKS[2], episode_steps=150)
    return root


def make_run(data_dir: Path, out: Path, *overrides: str, tasks=TASKS):
    """A smoke-sized run of ``tasks`` with two RL seeds, so two pretraining seeds (``pretrain_per_seed``)."""
    torch.set_num_threads(1)
    config = load_config("smoke", [f"run.tasks={','.join(tasks)}", "rl.seeds=2", *overrides])
    layout = prepare_run_dir(config, out)
    for task in tasks:
        shutil.copytree(data_dir / task, layout.dataset(task))
    return config, layout


def _files(layout: RunLayout, method: str, pattern: str) -> dict[str, bytes]:
    root = layout.pretrain_method(method)
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.glob(pattern))}


def round_files(layout: RunLayout, method: str) -> dict[str, bytes]:
    """Every pretraining seed's round logs, by ``seed<k>/rounds/round_XXXX.json``."""
    return _files(layout, method, "seed*/rounds/round_*.json")


def encoder_files(layout: RunLayout, method: str) -> dict[str, bytes]:
    """Every pretraining seed's encoder files and final-fit log, by path below ``pretrain/<method>``."""
    return _files(layout, method, "seed*/encoders/*.safetensors") | _files(layout, method, "seed*/final_fit.json")


def global_params(layout: RunLayout, method: str, seed: int = 0) -> dict[str, np.ndarray]:
    return {k: v for k, v in load_arrays(layout.pretraining(method, seed) / "state.npz").items()
            if k.startswith("global::")}


@pytest.fixture(scope="module")
def embedded_fdrl(data_dir, tmp_path_factory):
    """One uninterrupted embedded fdrl run (3 clients, 2 rounds), the reference of several tests."""
    config, layout = make_run(data_dir, tmp_path_factory.mktemp("embedded") / "run")
    assert pretrain_encoders(config, layout, "fdrl") is True
    return config, layout


def test_embedded_fdrl_writes_round_logs_and_encoder_files(embedded_fdrl):
    from tests.representation_reference import load_modules

    config, layout = embedded_fdrl
    logs = [read_json(layout.rounds("fdrl") / f"round_{r:04d}.json") for r in (1, 2)]
    for r, log in enumerate(logs, start=1):
        assert log["round"] == r and log["clients"] == TASKS and log["participants"] == TASKS
        w = np.array(log["weights"])
        assert abs(w.sum() - 1) < 1e-12 and np.all(w >= (1 - config.federation.uniform_mix) / 3 - 1e-12)
        assert log["effective_clients"] == pytest.approx(1 / np.sum(w**2))
        assert len(log["similarity"]) == 3 and log["excluded"] == {}
        assert set(log["losses"]) == set(TASKS)
        assert len(log["losses"]["reach-v3"]) == config.representation.local_epochs
    for task in TASKS:
        encoder, dynamics = load_modules(layout.encoder("fdrl", task))
        assert encoder(torch.zeros(2, 39)).shape == (2, 16)
    # global_mix = 1: every client's encoder equals the final global encoder; F_phi stays local
    g = global_params(layout, "fdrl")
    from fdrl.io import load_tensors

    files = [load_tensors(layout.encoder("fdrl", t)) for t in TASKS]
    for f in files:
        np.testing.assert_array_equal(f["encoder.net.0.weight"].numpy(), g["global::encoder.net.0.weight"])
    assert not np.array_equal(files[0]["dynamics.net.0.weight"].numpy(), files[1]["dynamics.net.0.weight"].numpy())
    assert layout.stage_marker("pretrain-fdrl").is_file()
    assert pretrain_encoders(config, layout, "fdrl") is False
    events = list((layout.tensorboard / "pretrain" / "fdrl" / "seed1").glob("events.out.tfevents.*"))
    assert events and events[0].stat().st_size > 0  # weights and losses per round for TensorBoard


class StopAfter(NullProgress):
    """Interrupts the run like Ctrl-C once ``rounds`` rounds have completed."""

    def __init__(self, rounds: int):
        self.rounds, self.done, self.first = rounds, 0, None

    def advance(self, name: str, n: int = 1) -> None:
        if self.first is None:
            self.first = n  # the first call reports the rounds already done (resume point)
        self.done += n
        if self.done >= self.rounds:
            raise KeyboardInterrupt


def test_killed_run_resumes_from_the_last_round_with_the_same_result(embedded_fdrl, data_dir, tmp_path):
    config, layout = make_run(data_dir, tmp_path / "run")
    with pytest.raises(KeyboardInterrupt):
        pretrain_encoders(config, layout, "fdrl", StopAfter(1))
    assert sorted(round_files(layout, "fdrl")) == ["seed0/rounds/round_0001.json", "seed1/rounds/round_0001.json"]
    assert not layout.encoder("fdrl", TASKS[0]).exists()
    first_round = layout.rounds("fdrl") / "round_0001.json"
    stamp = first_round.stat().st_mtime_ns
    progress = StopAfter(99)
    assert pretrain_encoders(config, layout, "fdrl", progress) is True
    assert progress.first == 2  # resumed after round 1 of both seeds
    assert first_round.stat().st_mtime_ns == stamp  # round 1 was not redone
    _, reference = embedded_fdrl
    assert round_files(layout, "fdrl") == round_files(reference, "fdrl")
    assert encoder_files(layout, "fdrl") == encoder_files(reference, "fdrl")


def test_worker_processes_give_bit_identical_results(embedded_fdrl, data_dir, tmp_path):
    config, layout = make_run(data_dir, tmp_path / "run", "federation.embedded_workers=2")
    assert pretrain_encoders(config, layout, "fdrl")
    _, reference = embedded_fdrl
    assert round_files(layout, "fdrl") == round_files(reference, "fdrl")
    assert encoder_files(layout, "fdrl") == encoder_files(reference, "fdrl")


def test_each_pretraining_seed_equals_a_lone_pretraining_with_that_seed(embedded_fdrl, data_dir, tmp_path):
    from fdrl.federation.inprocess import run_embedded

    config, reference = embedded_fdrl
    seed0, seed1 = (reference.encoder("fdrl", TASKS[0], k).read_bytes() for k in (0, 1))
    assert seed0 != seed1  # the seeds differ in initialisation, minibatch order and wrong actions
    assert read_json(reference.rounds("fdrl", 1) / "round_0001.json")["seed"] == 1
    config, alone = make_run(data_dir, tmp_path / "run")
    run_embedded(config, alone, "fdrl", "cpu", seeds=[1])  # seed 1 on its own, a stack of 3 clients
    got, want = round_files(alone, "fdrl"), round_files(reference, "fdrl")
    assert sorted(got) == ["seed1/rounds/round_0001.json", "seed1/rounds/round_0002.json"]
    assert all(got[name] == want[name] for name in got)
    got, want = encoder_files(alone, "fdrl"), encoder_files(reference, "fdrl")
    assert got and all(got[name] == want[name] for name in got)


def test_seeds_saved_at_different_rounds_catch_up_to_the_uninterrupted_result(embedded_fdrl, data_dir, tmp_path):
    from fdrl.federation.inprocess import run_embedded

    config, layout = make_run(data_dir, tmp_path / "run")
    with pytest.raises(KeyboardInterrupt):  # seed 0 completes round 1, seed 1 has not started (a kill in between)
        run_embedded(config, layout, "fdrl", "cpu", StopAfter(1), seeds=[0])
    assert sorted(round_files(layout, "fdrl")) == ["seed0/rounds/round_0001.json"]
    assert pretrain_encoders(config, layout, "fdrl") is True
    _, reference = embedded_fdrl
    assert round_files(layout, "fdrl") == round_files(reference, "fdrl")
    assert encoder_files(layout, "fdrl") == encoder_files(reference, "fdrl")


def test_final_dynamics_fit_keeps_the_encoder_and_lowers_the_held_out_dynamics_loss(embedded_fdrl, data_dir,
                                                                                   tmp_path):
    from fdrl.data import load_client_data
    from fdrl.io import load_tensors
    from fdrl.representation.local_training import validation_diagnostics
    from fdrl.representation.model import load_representation

    config, fitted = embedded_fdrl
    assert config.representation.final_dynamics_epochs > 0
    _, unfitted = make_run(data_dir, tmp_path / "run", "representation.final_dynamics_epochs=0")
    assert pretrain_encoders(load_config(file=unfitted.config), unfitted, "fdrl")
    log = read_json(fitted.final_fit("fdrl", 0))
    assert log["epochs"] == config.representation.final_dynamics_epochs and sorted(log["clients"]) == sorted(TASKS)
    for task in TASKS:
        a, b = load_tensors(fitted.encoder("fdrl", task)), load_tensors(unfitted.encoder("fdrl", task))
        for name in a:
            if name.startswith("encoder."):
                assert torch.equal(a[name], b[name]), name  # the exported encoder is bit-unchanged by the fit
        assert not torch.equal(a["dynamics.net.0.weight"], b["dynamics.net.0.weight"])
        before, after = log["clients"][task]["before"], log["clients"][task]["after"]
        assert after["val_dynamics"] < before["val_dynamics"], task  # eq 6 on held-out episodes went down
        # "before" is the diagnostic of the pair exported without the fit (the same wrong-action draw)
        from fdrl.federation.protocol import final_fit_seed

        rng = np.random.default_rng(final_fit_seed(config.run.seed, task))
        validation = load_client_data(unfitted.dataset(task), task).validation
        unfitted_diag = validation_diagnostics(load_representation([unfitted.encoder("fdrl", task)]), validation, rng)
        assert unfitted_diag == pytest.approx(before, rel=1e-6)
        assert read_json(unfitted.final_fit("fdrl", 0))["clients"][task]["after"] == \
            read_json(unfitted.final_fit("fdrl", 0))["clients"][task]["before"]


def test_round_logs_carry_held_out_diagnostics_of_every_client(embedded_fdrl):
    _, layout = embedded_fdrl
    log = read_json(layout.rounds("fdrl", 1) / "round_0002.json")
    assert sorted(log["diagnostics"]) == sorted(TASKS)
    for diag in log["diagnostics"].values():
        assert diag["val_mse_ratio"] == pytest.approx(diag["val_dynamics"] / diag["val_trivial_dynamics"])
        assert 0.0 <= diag["val_wrong_action_accuracy"] <= 1.0


@pytest.mark.parametrize(("overrides", "cores", "device", "expected"), [
    (["federation.embedded_workers=3"], 8, "cpu", 3),           # explicit counts are kept (at most one per client)
    (["federation.embedded_workers=9"], 8, "cpu", 7),
    ([], 2, "cpu", 2),                                          # paper sizes: 100 x 20 x 62 = 124,000 planned steps
    ([], 16, "cpu", 7),                                         # ... one worker per core, at most one per client
    ([], 16, "cuda", 1),                                        # a GPU stack stays in one process
    (["federation.rounds=4"], 2, "cpu", 1),                     # 4 x 20 x 62 = 4,960 < 5,000 planned steps
    (["federation.rounds=5"], 2, "cpu", 2),                     # 6,200 >= 5,000
])
def test_auto_worker_count_follows_cores_clients_device_and_run_length(monkeypatch, overrides, cores, device,
                                                                        expected):
    from fdrl.federation import inprocess

    monkeypatch.setattr(inprocess, "usable_cores", lambda: cores)
    assert inprocess.worker_count(load_config(None, overrides), 7, device) == expected


def test_smoke_and_demo_presets_stay_in_one_eager_process():
    from fdrl.federation.inprocess import worker_count
    from fdrl.representation.step import use_compiled_step

    for preset in ("smoke", "demo"):
        config = load_config(preset, [])
        assert worker_count(config, len(config.run.tasks), "cpu") == 1
        rows = (config.collect.random_episodes + config.collect.expert_episodes) * config.run.episode_steps
        assert use_compiled_step(config, "embedded", [rows]) is False


def test_fedavg_and_centralized(data_dir, tmp_path):
    config, layout = make_run(data_dir, tmp_path / "run")
    assert pretrain_encoders(config, layout, "fedavg")
    log = read_json(layout.rounds("fedavg") / "round_0002.json")
    assert log["weights"] == [1 / 3] * 3 and log["effective_clients"] == pytest.approx(3.0)
    assert all(s is not None for s in log["similarity"])
    assert pretrain_encoders(config, layout, "centralized")
    log = read_json(layout.rounds("centralized") / "round_0001.json")
    assert log["clients"] == ["pooled"] and log["weights"] == [1.0]
    total = sum(read_json(layout.dataset(t) / "manifest.json")["splits"]["train"]["transitions"] for t in TASKS)
    assert log["num_examples"] == {"pooled": total}
    blobs = {layout.encoder("centralized", t).read_bytes() for t in TASKS}
    assert len(blobs) == 1  # every task gets the same pooled encoder


@pytest.mark.parametrize("share_dynamics", [True, False])
def test_partial_global_mix_and_share_dynamics_through_real_rounds(data_dir, tmp_path, share_dynamics):
    """Eq 13 and 14 by hand from the saved pieces: the last round's global parameters are the logged weights
    times the clients' saved parameters, and each exported client is mix * global + (1 - mix) * local for the
    shared names (the encoder, plus F_phi with ``share_dynamics``); unshared F_phi stays the client's own."""
    from fdrl.federation.records import load_state
    from fdrl.io import load_tensors

    mix, tasks = 0.3, TASKS[:2]
    config, layout = make_run(data_dir, tmp_path / "run", f"federation.global_mix={mix}", "rl.seeds=1",
                              f"federation.share_dynamics={str(share_dynamics).lower()}",
                              "representation.final_dynamics_epochs=0", tasks=tasks)  # export the pair as trained
    assert pretrain_encoders(config, layout, "fdrl")
    state = load_state(layout, "fdrl")
    weights = read_json(layout.rounds("fdrl") / f"round_{config.federation.rounds:04d}.json")["weights"]
    shared = {n for n in state.global_params}
    assert {n.split(".")[0] for n in shared} == ({"encoder", "dynamics"} if share_dynamics else {"encoder"})
    for name in shared:
        by_hand = sum(w * state.clients[t][name].astype(np.float64) for w, t in zip(weights, tasks, strict=True))
        np.testing.assert_array_equal(state.global_params[name], by_hand.astype(np.float32))
    for task in tasks:
        exported, local = load_tensors(layout.encoder("fdrl", task)), state.clients[task]
        for name in (n for n in exported if ".net." in n):
            got = exported[name].numpy()
            if name in shared:
                mixed = mix * state.global_params[name].astype(np.float64) + (1 - mix) * local[name].astype(np.float64)
                np.testing.assert_array_equal(got, mixed.astype(np.float32))
                assert not np.array_equal(got, local[name]) and not np.array_equal(got, state.global_params[name])
            else:
                np.testing.assert_array_equal(got, local[name])


def test_a_client_that_raises_is_excluded_and_the_others_are_unchanged(data_dir, tmp_path):
    from fdrl.data import load_client_data
    from fdrl.federation.client import client_round, create_stack, initial_global
    from fdrl.federation.inprocess import robust_client_round
    from fdrl.federation.protocol import Member

    config, layout = make_run(data_dir, tmp_path / "run")
    data = [load_client_data(layout.dataset(t), t) for t in TASKS]
    broken = load_client_data(layout.dataset(TASKS[1]), TASKS[1])
    broken.train = broken.train.take(np.arange(10))  # fewer rows than a minibatch: local training raises
    theta0 = {0: initial_global(config)}
    members = [Member(0, t) for t in TASKS]
    stack = create_stack(config, [0, 0, 0], "cpu")
    replies, failures = robust_client_round(stack, members, [data[0], broken, data[2]], theta0, 1, config, "cpu",
                                            "fdrl")
    assert [r.client for r in replies.values()] == [TASKS[0], TASKS[2]]
    assert list(failures) == [members[1]] and "DataError" in failures[members[1]]
    pair = create_stack(config, [0, 0], "cpu")
    expected = client_round(pair, [members[0], members[2]], [data[0], data[2]], theta0, 1, config)
    for got, want in zip(replies.values(), expected, strict=True):
        np.testing.assert_array_equal(got.summary, want.summary)
        for name in want.arrays:
            np.testing.assert_array_equal(got.arrays[name], want.arrays[name])
    # the failed client keeps its state from before the round
    fresh = create_stack(config, [0], "cpu")
    np.testing.assert_array_equal(stack.state_arrays(1)["adam.exp_avg"], fresh.state_arrays(0)["adam.exp_avg"])


def test_a_round_without_valid_replies_stops_with_one_clear_error(data_dir, tmp_path):
    config, layout = make_run(data_dir, tmp_path / "run", "federation.update_norm_bound=1e-9")
    with pytest.raises(FederationError, match="round 1 of fdrl pretraining got no valid client reply") as info:
        pretrain_encoders(config, layout, "fdrl")
    assert "update_norm_bound" in str(info.value) and "\n" not in str(info.value)
    assert not layout.stage_marker("pretrain-fdrl").exists()
    assert not (layout.pretraining("fdrl") / "state.npz").exists()


# ----------------------------------------------------------------------------- Flower simulation


@pytest.mark.slow
def test_flower_simulation_matches_the_embedded_runner_bit_for_bit(embedded_fdrl, data_dir, tmp_path):
    """Also: the Flower clients' ``run.device = cpu`` equals the reference's ``auto`` (this CPU machine)."""
    config, layout = make_run(data_dir, tmp_path / "run", "federation.engine=flower", "run.device=cpu")
    assert embedded_fdrl[0].run.device == "auto"
    assert pretrain_encoders(config, layout, "fdrl") is True
    _, reference = embedded_fdrl
    assert round_files(layout, "fdrl") == round_files(reference, "fdrl")
    assert encoder_files(layout, "fdrl") == encoder_files(reference, "fdrl")
    got, want = global_params(layout, "fdrl"), global_params(reference, "fdrl")
    assert sorted(got) == sorted(want) and all(np.array_equal(got[k], want[k]) for k in want)


@pytest.mark.slow
def test_flower_simulation_of_centralized_matches_the_embedded_runner_bit_for_bit(data_dir, tmp_path):
    """The pooled baseline (one client, ``pooled``) through a Flower SuperNode equals the embedded run."""
    runs = {}
    for engine in ("embedded", "flower"):
        config, layout = make_run(data_dir, tmp_path / engine, f"federation.engine={engine}", "rl.seeds=1")
        assert pretrain_encoders(config, layout, "centralized") is True
        runs[engine] = layout
    got, want = runs["flower"], runs["embedded"]
    assert round_files(got, "centralized") == round_files(want, "centralized") != {}
    assert encoder_files(got, "centralized") == encoder_files(want, "centralized")
    assert read_json(got.rounds("centralized") / "round_0001.json")["clients"] == ["pooled"]
    g, w = global_params(got, "centralized"), global_params(want, "centralized")
    assert sorted(g) == sorted(w) and all(np.array_equal(g[k], w[k]) for k in w)


@pytest.mark.slow
def test_flower_client_that_raises_in_one_round_does_not_stop_the_run(data_dir, tmp_path):
    from fdrl.federation.flower.simulation import run_simulation

    from .flower_faults import faulty_client_app

    tasks = TASKS[:2]
    config, layout = make_run(data_dir, tmp_path / "run", "federation.engine=flower", tasks=tasks)
    run_simulation(config, layout, "fedavg", client_app=faulty_client_app(fail_at={tasks[1]: 1}))
    first = read_json(layout.rounds("fedavg") / "round_0001.json")
    second = read_json(layout.rounds("fedavg") / "round_0002.json")
    assert first["participants"] == [tasks[0]] and first["weights"] == [1.0, 0.0]
    assert tasks[1] in first["excluded"] or any(k.startswith("node") for k in first["excluded"])
    assert second["participants"] == tasks and second["weights"] == [0.5, 0.5]
    assert all(layout.encoder("fedavg", t).is_file() for t in tasks)


class CrashAfter(NullProgress):
    """Crashes the server (an exception in the ServerApp) once ``rounds`` rounds have completed."""

    def __init__(self, rounds: int):
        self.rounds, self.done = rounds, 0

    def advance(self, name: str, n: int = 1) -> None:
        self.done += n
        if self.done >= self.rounds:
            raise RuntimeError("server crashed")


@pytest.mark.slow
def test_flower_run_killed_after_a_round_resumes_with_the_same_result(embedded_fdrl, data_dir, tmp_path):
    from fdrl.federation.flower.simulation import run_simulation

    config, layout = make_run(data_dir, tmp_path / "run", "federation.engine=flower")
    with pytest.raises(RuntimeError, match="server crashed"):
        run_simulation(config, layout, "fdrl", CrashAfter(1))
    assert sorted(round_files(layout, "fdrl")) == ["seed0/rounds/round_0001.json"]  # Flower serves seeds in turn
    stamp = (layout.rounds("fdrl") / "round_0001.json").stat().st_mtime_ns
    assert pretrain_encoders(config, layout, "fdrl") is True  # a new simulation: clients resume from their checkpoints
    assert (layout.rounds("fdrl") / "round_0001.json").stat().st_mtime_ns == stamp
    _, reference = embedded_fdrl
    assert round_files(layout, "fdrl") == round_files(reference, "fdrl")
    assert encoder_files(layout, "fdrl") == encoder_files(reference, "fdrl")

