"""Federation faults: server-chosen client paths, orphaned workers, one client's NaN loss, damaged round logs."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from flwr.app import ConfigRecord, Context, RecordDict

from fdrl.cli import main
from fdrl.config import load_config, to_toml
from fdrl.errors import DataError, FederationError, TrainingError, check_finite
from fdrl.evaluation.results import load_rounds
from fdrl.federation.protocol import Member, round_seed
from fdrl.io import load_arrays, read_json
from fdrl.layout import RunLayout
from tests.flower_faults import faulty_client_app
from tests.flower_processes import alive, descendants, send

FDRL = Path(sys.executable).with_name("fdrl")
TASKS = ["reach-v3", "drawer-close-v3"]
SMOKE = ["--preset", "smoke", "--set", f"run.tasks={','.join(TASKS)}", "--set", "run.torch_threads=1",
         "--set", "representation.local_epochs=2"]


def run_dir(small_datasets, out: Path) -> Path:
    source, _ = small_datasets
    for task in TASKS:
        shutil.copytree(source.dataset(task), out / "data" / task)
    return out


# ----------------------------------------------------------------------------- 1. client paths


def train_message(server_dir: str) -> SimpleNamespace:
    """What ``client_context`` reads of a server's train message (a real Message needs a live run)."""
    config = load_config("smoke", [f"run.tasks={','.join(TASKS)}"])
    record = ConfigRecord({"config-toml": to_toml(config), "method": "fdrl", "run-dir": server_dir, "fdrl-round": 1})
    return SimpleNamespace(content=RecordDict({"config": record}))


def node(**config) -> Context:
    return Context(run_id=1, node_id=1, node_config={"partition-id": 1, "num-partitions": 2, **config},
                   state=RecordDict(), run_config={})


def test_a_deployed_client_never_uses_the_run_directory_the_server_sends(tmp_path):
    from fdrl.federation.flower.client_app import client_context

    message = train_message("/etc/evil")
    with pytest.raises(FederationError, match="no run-dir in its node config") as info:
        client_context(message, node())
    assert "--node-config" in str(info.value) and "\n" not in str(info.value)
    _, layout, method, member, round_number = client_context(message, node(**{"run-dir": str(tmp_path)}))
    assert (layout.root, method, member, round_number) == (tmp_path, "fdrl", Member(0, TASKS[1]), 1)
    # the simulation engine (one trusted process tree) may use the server's run directory
    _, layout, *_ = client_context(message, node(), server_paths=True)
    assert layout.root == Path("/etc/evil")


# ----------------------------------------------------------------------------- 2. orphaned workers


def test_sigkill_of_the_main_process_leaves_no_embedded_worker_running(small_datasets, tmp_path):
    out = run_dir(small_datasets, tmp_path / "run")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    proc = subprocess.Popen([str(FDRL), "pretrain", *SMOKE, "--set", "federation.rounds=50", "--set",
                             "federation.embedded_workers=2", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, start_new_session=True)
    tree: set[int] = set()
    try:
        deadline = time.monotonic() + 300
        while not (RunLayout(out).rounds("fdrl") / "round_0001.json").exists():
            assert proc.poll() is None and time.monotonic() < deadline, "the run stopped before its first round"
            time.sleep(0.05)
        tree = descendants(proc.pid)
        assert len(tree) >= 2, tree  # the two workers (and multiprocessing's resource tracker)
        os.kill(proc.pid, signal.SIGKILL)  # the main process only, not its process group
        proc.wait(timeout=30)
        deadline = time.monotonic() + 60  # generous: the loop ends as soon as every worker is gone
        while time.monotonic() < deadline and any(alive(pid) for pid in tree):
            time.sleep(0.1)
        survivors = {pid for pid in tree if alive(pid)}
        assert not survivors, f"processes {survivors} outlived their SIGKILLed parent"
    finally:
        for pid in {proc.pid, *tree}:
            send(pid, signal.SIGKILL)
        proc.wait(timeout=30)


# ----------------------------------------------------------------------------- 3. one client's NaN loss


def nan_in_round(monkeypatch, client: str, round_number: int, seed: int = 0) -> None:
    """Make ``client``'s loss NaN at its last local epoch of ``round_number`` (embedded engine, in process)."""
    from fdrl.representation.local_training import ClientStack

    real = ClientStack.train_round
    target = round_seed(seed, client, round_number)

    def train_round(self, data, epochs, seeds):
        history = real(self, data, epochs, seeds)
        if target in seeds:
            check_finite(float("nan"), what="representation loss state_total",
                         where=f"client {list(seeds).index(target)}, epoch {epochs - 1}", epoch=epochs - 1)
        return history

    monkeypatch.setattr(ClientStack, "train_round", train_round)


NEEDLES = ["representation loss state_total became nan in stage 'pretrain'",
           f"method fdrl, client {TASKS[1]}, pretraining seed 0, round 2, epoch",
           "pretrain/fdrl/seed0/state.npz keeps round 1",
           "representation.learning_rate", "fdrl pretrain --method fdrl"]


def test_one_clients_nan_loss_stops_the_embedded_run_naming_client_round_and_epoch(monkeypatch, capsys,
                                                                                    small_datasets, tmp_path):
    out = run_dir(small_datasets, tmp_path / "run")
    nan_in_round(monkeypatch, TASKS[1], 2)
    rc = main(["pretrain", *SMOKE, "--set", "federation.rounds=3", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "Traceback" not in err and "\n" not in err, err
    for needle in [*NEEDLES, "epoch 1"]:
        assert needle in err, (needle, err)
    rounds = RunLayout(out).rounds("fdrl")
    assert sorted(p.name for p in rounds.glob("*.json")) == ["round_0001.json"]
    assert int(load_arrays(RunLayout(out).pretraining("fdrl") / "state.npz")["round"]) == 1


DIVERGING_LR = 300.0
"""A representation learning rate at which the smoke run's loss really overflows in its first round (measured:
80 and below never overflowed in 8 rounds, 85 and above did in round 1; rates in between overflow later but leave
a saved state that overflows even at 1e-4, so the test stays well above the threshold)."""


def set_representation_lr(config: Path, value: float) -> None:
    """The advised fix: edit ``learning_rate`` of the ``[representation]`` table of the run's config.toml."""
    head, sep, tail = config.read_text().partition("[representation]\n")
    table, rest_sep, rest = tail.partition("\n[")
    lines = [f"learning_rate = {value!r}" if line.startswith("learning_rate =") else line for line in
             table.splitlines()]
    assert lines != table.splitlines(), "no learning_rate in [representation]"
    config.write_text(head + sep + "\n".join(lines) + rest_sep + rest)


def test_a_real_divergence_stops_the_run_and_the_rerun_resumes_only_after_the_advised_fix(capsys, small_datasets,
                                                                                          tmp_path):
    """No fault hook: a too large representation.learning_rate makes the loss overflow in round 1. The rerun
    without a fix diverges again the same way; after lowering the rate in config.toml (the advised fix) the same
    command completes. (Resuming from a saved round after a NaN is the monkeypatched test above.)"""
    import re

    out, rounds = run_dir(small_datasets, tmp_path / "run"), 3
    layout = RunLayout(out)
    args = [*SMOKE, "--set", f"federation.rounds={rounds}", "--set", f"representation.learning_rate={DIVERGING_LR}"]
    rc = main(["pretrain", *args, "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "Traceback" not in err and "\n" not in err, err
    found = re.search(r"representation loss \w+ became (nan|inf) in stage 'pretrain' \(method fdrl, client "
                      r"[\w-]+, pretraining seed 0, round 1, epoch \d+\)", err)
    assert found and "no round had completed, nothing was saved" in err and "representation.learning_rate" in err, err
    assert not list(layout.rounds("fdrl").glob("*.json")) and not (layout.pretraining("fdrl") / "state.npz").exists()

    assert main(["pretrain", "--method", "fdrl", "--out", str(out)]) == 2  # no fix: the same divergence
    assert capsys.readouterr().err.strip() == err

    set_representation_lr(layout.config, 1e-4)
    assert load_config(file=layout.config).representation.learning_rate == 1e-4
    assert load_config(file=layout.config).rl.learning_rate == 3e-4  # (the RL rate is not the one edited)
    rc = main(["pretrain", "--method", "fdrl", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    logs = [read_json(layout.rounds("fdrl") / f"round_{r:04d}.json") for r in range(1, rounds + 1)]
    assert [log["participants"] for log in logs] == [TASKS] * rounds
    assert int(load_arrays(layout.pretraining("fdrl") / "state.npz")["round"]) == rounds
    assert all(layout.encoder("fdrl", t).is_file() for t in TASKS)


def test_a_client_that_raises_is_still_excluded_not_stopping_the_run(monkeypatch, small_datasets, tmp_path):
    from fdrl.representation.local_training import ClientStack

    out = run_dir(small_datasets, tmp_path / "run")
    real, target = ClientStack.train_round, round_seed(0, TASKS[0], 1)

    def train_round(self, data, epochs, seeds):
        if target in seeds:
            raise RuntimeError("client crashed")
        return real(self, data, epochs, seeds)

    monkeypatch.setattr(ClientStack, "train_round", train_round)
    assert main(["pretrain", *SMOKE, "--set", "federation.rounds=1", "--out", str(out)]) == 0
    log = read_json(RunLayout(out).rounds("fdrl") / "round_0001.json")
    assert log["participants"] == [TASKS[1]] and "RuntimeError: client crashed" in log["excluded"][TASKS[0]]


@pytest.mark.slow
def test_one_clients_nan_loss_stops_the_flower_run_with_the_same_error(small_datasets, tmp_path):
    from fdrl.federation.flower.simulation import run_simulation
    from fdrl.pipeline import prepare_run_dir

    config = load_config("smoke", [f"run.tasks={','.join(TASKS)}", "run.torch_threads=1",
                                   "representation.local_epochs=2", "federation.rounds=3"])
    layout = prepare_run_dir(config, run_dir(small_datasets, tmp_path / "run"))
    with pytest.raises(TrainingError) as info:
        run_simulation(config, layout, "fdrl", client_app=faulty_client_app(diverge_at={TASKS[1]: 2}))
    for needle in [*NEEDLES, "epoch 0"]:
        assert needle in str(info.value), (needle, str(info.value))
    assert sorted(p.name for p in layout.rounds("fdrl").glob("*.json")) == ["round_0001.json"]
    assert int(load_arrays(layout.pretraining("fdrl") / "state.npz")["round"]) == 1


# ----------------------------------------------------------------------------- 4. damaged round logs


@pytest.mark.parametrize("content", ["{\"round\": 1, \"clie", "[1, 2]"])
def test_a_corrupt_round_log_names_the_real_fix(tmp_path, content):
    layout = RunLayout(tmp_path)
    layout.rounds("fedavg").mkdir(parents=True)
    (layout.rounds("fedavg") / "round_0001.json").write_text(content)
    with pytest.raises(DataError) as info:
        load_rounds(layout, "fedavg")
    message = str(info.value)
    assert "round_0001.json is corrupt" in message and "\n" not in message
    for needle in (str(layout.pretrain_method("fedavg")), "stages/pretrain-fedavg.done",
                   "fdrl pretrain --method fedavg"):
        assert needle in message, (needle, message)
    assert "rerun the stage that writes it" not in message


# ----------------------------------------------------------------------------- 5. a stuck embedded worker


def _is_worker(pid: int) -> bool:
    """A multiprocessing worker (not its resource tracker)."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False
    return b"spawn_main" in cmdline


def two_groups(small_datasets, tmp_path, workers: int = 2):
    """The embedded engine's client groups of both clients: one worker process each (one stack here for 1)."""
    from fdrl.federation.inprocess import _Groups, fresh_states

    config = load_config("smoke", [f"run.tasks={','.join(TASKS)}", "run.torch_threads=1",
                                   f"federation.embedded_workers={workers}"])
    layout = RunLayout(run_dir(small_datasets, tmp_path / "run"))
    members = [Member(0, t) for t in TASKS]
    return _Groups(config, layout, "fdrl", members, "cpu", fresh_states(config, members, "cpu"))


def test_a_round_past_its_deadline_excludes_the_group_and_restarts_it(small_datasets, tmp_path):
    """The timeout logic without wall-clock races: a finished round counts even past its deadline; a pending one
    (deadline passed) is a timeout; the group restarts from ``before``."""
    from concurrent.futures import Future

    groups = two_groups(small_datasets, tmp_path, workers=1)
    try:
        (member, _), (pool, _) = groups.members, groups.pools[0]
        done: Future = Future()
        done.set_result(({member: "reply"}, {}, {member: {"w": np.ones(2)}}))
        past = time.monotonic() - 1.0
        assert groups._result(0, done, past, 4.0) == done.result() and groups.pools[0][0] is pool
        replies, failures, states = groups._result(0, Future(), past, 4.0)
        assert (replies, failures) == ({}, dict.fromkeys(groups.members, "no reply within "
                                                                          "federation.client_timeout_s=4 s"))
        assert states == groups.before and groups.pools[0][0] is not pool  # restarted from the states before
    finally:
        groups.close()


@pytest.mark.slow
def test_a_worker_found_dead_at_submit_time_excludes_its_clients_and_restarts(small_datasets, tmp_path):
    """A real worker whose pool noticed its death before the round: the round's future holds the
    BrokenProcessPool, its client is left out as dead and its group restarts from ``before`` with a fresh worker."""
    from concurrent.futures.process import BrokenProcessPool

    groups = two_groups(small_datasets, tmp_path)
    try:
        (pool, ready), _ = groups.pools
        ready.result()  # started, its data loaded
        (dead,) = pool.processes()
        pool.kill()
        with pytest.raises(BrokenProcessPool):  # the pool has noticed (a future of it fails: no clock involved)
            pool.submit(getattr, "compiled").result()
        member = Member(0, TASKS[0])
        replies, failures, states = groups._result(0, groups._submit(0, {}, 2), time.monotonic() + 60, 4.0)
        assert (replies, failures, states) == ({}, {member: "its worker process died"}, {member: groups.before[member]})
        fresh, ready = groups.pools[0]
        assert ready.result() in (True, False)  # a fresh worker started
        assert fresh.processes()[0].pid != dead.pid and not alive(dead.pid)
    finally:
        groups.close()


@pytest.mark.slow
def test_a_worker_dead_before_the_final_fit_is_one_line_error(small_datasets, tmp_path):
    """A client group's worker that dies before the final dynamics fit (eq 14) stops it with a one-line error naming
    the group's clients (the other group's fit completes; no wait on a clock)."""
    from fdrl.federation.client import initial_global

    groups = two_groups(small_datasets, tmp_path)
    try:
        (pool, ready), _ = groups.pools
        ready.result()
        pool.kill()
        with pytest.raises(TrainingError) as info:
            groups.finish({0: initial_global(groups.args[0], "cpu", 0)})
        assert str(info.value).startswith(f"a worker process died while fitting the final dynamics of fdrl's "
                                          f"clients {TASKS[0]} (seed 0) (killed from outside") and \
            "\n" not in str(info.value)
    finally:
        groups.close()


def test_an_error_making_a_workers_group_is_raised_by_its_tasks_as_itself():
    """``make`` failing in a worker does not break the pool: each task raises its error (one line), as ``make``
    does with 0 workers."""
    from fdrl.workers import WorkerPool

    for workers in (0, 1):
        with pytest.raises(DataError, match="^no dataset$"), WorkerPool(workers, 1, _no_dataset) as pool:
            pool.submit(id).result()


def _no_dataset():
    raise DataError("no dataset")


def record_worker_pools(monkeypatch) -> list:
    """Every ``WorkerPool`` the embedded engine makes, in order, each with ``members`` (its client group's)."""
    from fdrl.federation import inprocess

    made: list = []

    class Recorded(inprocess.WorkerPool):
        def __init__(self, workers, threads, make, args) -> None:
            super().__init__(workers, threads, make, args)
            self.members = args[3]
            made.append(self)

    monkeypatch.setattr(inprocess, "WorkerPool", Recorded)
    return made


class AfterFirstRound:
    """A ``Progress`` that, at the progress call that follows the saved round 1 (event-driven, no clock), calls
    ``act(pid)`` on the first worker group's one process and keeps the pid in ``pids``."""

    def __init__(self, made: list, act) -> None:
        self.made, self.act, self.pids = made, act, []

    def start(self, name, total) -> None:
        pass

    def info(self, message) -> None:
        pass

    def advance(self, name, n=1) -> None:
        if n and not self.pids:
            (process,) = self.made[0].processes()
            pid = process.pid
            self.act(pid)
            self.pids.append(pid)


@pytest.mark.slow
def test_a_stuck_embedded_worker_is_left_out_of_the_round_and_restarted(monkeypatch, small_datasets, tmp_path):
    """SIGSTOP the worker of the first client group after round 1 (event-driven, as the SIGKILL test below): it
    cannot answer round 2, so at federation.client_timeout_s its client is left out as a timeout, the worker is
    killed and restarted from its state before round 2, and its client rejoins in round 3.

    No verdict depends on how long a healthy round takes on a loaded machine: the deadline can only pass for the
    stopped worker, which never answers; healthy workers are waited for until they reply."""
    from fdrl.federation import inprocess
    from fdrl.pipeline import prepare_run_dir

    progress = AfterFirstRound(record_worker_pools(monkeypatch), lambda pid: os.kill(pid, signal.SIGSTOP))
    stopped = progress.pids
    real_result = inprocess._Groups._result

    def patient(self, i, future, deadline, timeout_s):
        if {p.pid for p in self.pools[i][0].processes()} != set(stopped):  # a healthy worker: its reply, however late
            future.exception()
        return real_result(self, i, future, deadline, timeout_s)

    monkeypatch.setattr(inprocess._Groups, "_result", patient)
    config = load_config("smoke", [f"run.tasks={','.join(TASKS)}", "run.torch_threads=1", "federation.rounds=3",
                                   "representation.local_epochs=2", "federation.embedded_workers=2",
                                   "federation.client_timeout_s=2"])
    layout = prepare_run_dir(config, run_dir(small_datasets, tmp_path / "run"))
    try:
        inprocess.run_embedded(config, layout, "fdrl", "cpu", progress)
    finally:
        for pid in stopped:
            if alive(pid):  # (the test failed before the engine killed it: never leave a stopped process behind)
                send(pid, signal.SIGKILL)
    logs = [read_json(layout.rounds("fdrl") / f"round_{r:04d}.json") for r in (1, 2, 3)]
    assert [log["participants"] for log in logs] == [TASKS, [TASKS[1]], TASKS]
    assert logs[1]["excluded"] == {TASKS[0]: "failed: no reply within federation.client_timeout_s=2 s"}
    assert all(layout.encoder("fdrl", t).is_file() for t in TASKS)
    assert len(stopped) == 1 and not alive(stopped[0])  # the stuck worker was killed, not left behind


# ----------------------------------------------------------------------------- 6. a dead embedded worker


@pytest.mark.slow
def test_a_sigkilled_embedded_worker_is_left_out_of_one_round_and_restarted(monkeypatch, small_datasets, tmp_path):
    """SIGKILL the worker of the first client group after round 1 (event-driven: from the progress call that
    follows the saved round): round 2 excludes its client as dead, the group restarts from its state before
    round 2 and rejoins in round 3, and the run completes."""
    from fdrl.federation import inprocess
    from fdrl.pipeline import prepare_run_dir

    made = record_worker_pools(monkeypatch)

    def kill(pid: int) -> None:
        os.kill(pid, signal.SIGKILL)
        deadline = time.monotonic() + 60
        while alive(pid):
            assert time.monotonic() < deadline, f"worker {pid} survived SIGKILL"
            time.sleep(0.01)

    progress = AfterFirstRound(made, kill)
    killed = progress.pids

    config = load_config("smoke", [f"run.tasks={','.join(TASKS)}", "run.torch_threads=1", "federation.rounds=3",
                                   "federation.embedded_workers=2"])
    layout = prepare_run_dir(config, run_dir(small_datasets, tmp_path / "run"))
    inprocess.run_embedded(config, layout, "fdrl", "cpu", progress)
    assert [[m.client for m in pool.members] for pool in made] == [[TASKS[0]], [TASKS[1]], [TASKS[0]]] and killed
    logs = [read_json(layout.rounds("fdrl") / f"round_{r:04d}.json") for r in (1, 2, 3)]
    assert [log["participants"] for log in logs] == [TASKS, [TASKS[1]], TASKS]
    assert logs[1]["excluded"] == {TASKS[0]: "failed: its worker process died"}
    assert all(layout.encoder("fdrl", t).is_file() for t in TASKS)
    assert not alive(killed[0])  # a fresh worker (the third pool) served its client in round 3
