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

import pytest
from flwr.app import ConfigRecord, Context, RecordDict

from fdrl.cli import main
from fdrl.config import load_config, to_toml
from fdrl.errors import DataError, FederationError, TrainingError, check_finite
from fdrl.evaluation.results import load_rounds
from fdrl.federation.protocol import round_seed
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
    assert (layout.root, method, member.client, member.seed, round_number) == (tmp_path, "fdrl", TASKS[1], 0, 1)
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
        deadline = time.monotonic() + 5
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


def test_one_clients_nan_loss_stops_the_embedded_run_and_the_rerun_resumes(monkeypatch, capsys, small_datasets,
                                                                           tmp_path):
    out = run_dir(small_datasets, tmp_path / "run")
    nan_in_round(monkeypatch, TASKS[1], 2)
    rc = main(["pretrain", *SMOKE, "--set", "federation.rounds=3", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "Traceback" not in err and "\n" not in err, err
    for needle in [*NEEDLES, "epoch 1"]:
        assert needle in err, (needle, err)
    rounds = RunLayout(out).rounds("fdrl")
    assert sorted(p.name for p in rounds.glob("*.json")) == ["round_0001.json"]
    assert int(load_arrays(RunLayout(out).pretrain("fdrl") / "state.npz")["round"]) == 1
    stamp = (rounds / "round_0001.json").stat().st_mtime_ns

    monkeypatch.undo()
    config = out / "config.toml"
    text = config.read_text()
    assert "learning_rate = 0.0003" in text
    config.write_text(text.replace("learning_rate = 0.0003", "learning_rate = 0.0001", 1))
    assert main(["pretrain", "--method", "fdrl", "--out", str(out)]) == 0
    assert (rounds / "round_0001.json").stat().st_mtime_ns == stamp  # resumed, round 1 not redone
    assert [read_json(rounds / f"round_000{r}.json")["participants"] for r in (2, 3)] == [TASKS, TASKS]
    assert all(RunLayout(out).encoder("fdrl", t).is_file() for t in TASKS)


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
    assert int(load_arrays(layout.pretrain("fdrl") / "state.npz")["round"]) == 1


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


@pytest.mark.slow
def test_a_stuck_embedded_worker_is_left_out_of_the_round_and_restarted(small_datasets, tmp_path):
    """SIGSTOP one of two workers: its client is excluded after federation.client_timeout_s, then rejoins."""
    out = run_dir(small_datasets, tmp_path / "run")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    proc = subprocess.Popen([str(FDRL), "pretrain", *SMOKE, "--set", "federation.rounds=6", "--set",
                             "federation.embedded_workers=2", "--set", "federation.client_timeout_s=4",
                             "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env,
                            start_new_session=True)
    rounds = RunLayout(out).rounds("fdrl")
    stopped = None
    try:
        deadline = time.monotonic() + 300
        while not (rounds / "round_0001.json").exists():
            assert proc.poll() is None and time.monotonic() < deadline, "the run stopped before its first round"
            time.sleep(0.02)
        stopped = min(pid for pid in descendants(proc.pid) if _is_worker(pid))
        os.kill(stopped, signal.SIGSTOP)
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err.decode()[-2000:]
    finally:
        for pid in {proc.pid, *descendants(proc.pid)}:
            send(pid, signal.SIGKILL)
        proc.wait(timeout=30)
    logs = [read_json(rounds / f"round_{r:04d}.json") for r in range(1, 7)]
    hit = [r for r, log in enumerate(logs) if log["excluded"]]
    assert len(hit) == 1 and 1 <= hit[0] < 5, [log["excluded"] for log in logs]  # one round, not the last
    (client, reason), = logs[hit[0]]["excluded"].items()
    assert "federation.client_timeout_s=4 s" in reason and logs[hit[0]]["participants"] == [t for t in TASKS
                                                                                           if t != client]
    assert all(log["participants"] == TASKS for log in logs[hit[0] + 1:])  # restarted, it rejoins
    assert not alive(stopped)
