"""Loopback deployment: a real SuperLink and two SuperNodes on 127.0.0.1, driven by `flwr run`.

Every process the test starts runs in its own process group and is stopped at the end, also when the
test fails; the test then checks that none of them (or their children) is left running.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fdrl.config import load_config
from fdrl.federation.stage import pretrain_encoders
from fdrl.io import load_tensors
from fdrl.pipeline import prepare_run_dir

from .conftest import REPO
from .flower_processes import reserve_port, stop_all, wait_for_port

TASKS = ["reach-v3", "drawer-close-v3"]
BIN = Path(sys.executable).parent


@pytest.mark.slow
def test_loopback_superlink_and_two_supernodes(small_datasets, tmp_path):
    data_layout, _ = small_datasets
    config = load_config("smoke", [f"run.tasks={','.join(TASKS)}", "federation.rounds=1"])
    server = prepare_run_dir(config, tmp_path / "server")
    client_dirs = []
    for i, task in enumerate(TASKS):  # each client machine holds only its own task's data
        directory = tmp_path / f"client{i}"
        shutil.copytree(data_layout.dataset(task), directory / "data" / task)
        client_dirs.append(directory)

    link, node_ports = reserve_port(), [reserve_port(), reserve_port()]
    home = tmp_path / "flwr"
    home.mkdir()
    (home / "config.toml").write_text(
        f'[superlink]\ndefault = "loopback"\n\n[superlink.loopback]\naddress = "127.0.0.1:{link}"\ninsecure = true\n')
    env = os.environ | {"PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}", "FLWR_HOME": str(home),
                        "FLWR_TELEMETRY_ENABLED": "0", "FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION": "1"}
    processes: list[subprocess.Popen] = []
    logs = []

    def start(name: str, *args: str) -> subprocess.Popen:
        log = open(tmp_path / f"{name}.log", "w")  # noqa: SIM115 - closed in finally
        logs.append(log)
        p = subprocess.Popen([str(BIN / args[0]), *args[1:]], env=env, cwd=tmp_path, stdout=log,
                             stderr=subprocess.STDOUT, start_new_session=True)
        processes.append(p)
        return p

    survivors: set[int] = set()
    try:
        superlink = start("superlink", "flower-superlink", "--insecure", "--host", "127.0.0.1", "--port", str(link))
        wait_for_port(link, superlink)
        for i, directory in enumerate(client_dirs):
            start(f"supernode{i}", "flower-supernode", "--insecure", "--superlink", f"127.0.0.1:{link}",
                  "--port", str(node_ports[i]),
                  "--node-config", f"partition-id={i} num-partitions={len(TASKS)} run-dir='{directory}'")
        run = subprocess.run(
            [str(BIN / "flwr"), "run", str(REPO), "loopback", "--stream",
             "--run-config", f"run-dir='{server.root}' method='fdrl'"],
            env=env, cwd=tmp_path, capture_output=True, text=True, timeout=480)
        assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
        log = (server.rounds("fdrl") / "round_0001.json")
        assert log.is_file(), run.stdout[-3000:]
    finally:
        survivors = stop_all(processes)
        for f in logs:
            f.close()
    assert not survivors, f"processes still running after the test: {sorted(survivors)}"

    # every client wrote its own encoder file on its own "machine", identical to the embedded runner's
    reference = prepare_run_dir(config, tmp_path / "embedded")
    for task in TASKS:
        shutil.copytree(data_layout.dataset(task), reference.dataset(task))
    assert pretrain_encoders(config, reference, "fdrl")
    assert (server.rounds("fdrl") / "round_0001.json").read_bytes() == \
        (reference.rounds("fdrl") / "round_0001.json").read_bytes()
    for directory, task in zip(client_dirs, TASKS, strict=True):
        got = load_tensors(directory / "pretrain" / "fdrl" / "seed0" / "encoders" / f"{task}.safetensors")
        want = load_tensors(reference.encoder("fdrl", task))
        assert sorted(got) == sorted(want)
        assert all(np.array_equal(got[k].numpy(), want[k].numpy()) for k in want)
