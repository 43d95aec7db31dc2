"""Flower deployment over TLS on 127.0.0.1: a SuperLink, two SuperNodes, one fdrl round.

Everything is real: certificates from ``scripts/make_test_certs.sh``, ``flower-superlink`` with
TLS and SuperNode authentication (``--enable-supernode-auth``), two ``flower-supernode`` processes
holding the CA certificate and a registered key, and ``flwr run`` of this repository's Flower app
(fdrl pretraining, one round). Two intruders try to join at the same time and are refused:

- a SuperNode without the CA certificate: the TLS handshake fails (certificate verify failed);
- a SuperNode with the CA certificate but an unregistered key: the SuperLink refuses to activate it.

Every process runs in its own process group on loopback ports picked free at start; all of them
(and the SuperExec/app processes they spawn) are stopped in ``finally``, whatever happened, by
``tests/flower_processes.stop_all`` (SIGTERM to groups and descendants, then SIGKILL).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fdrl.config import load_config
from fdrl.io import read_json, write_bytes, write_text
from fdrl.pipeline import prepare_run_dir

from .flower_processes import reserve_port, stop_all

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
TASKS = ["reach-v3", "drawer-close-v3"]
CONNECTION = "fdrl-tls-test"


def make_key(directory: Path, name: str) -> Path:
    """An EC (P-384) key pair in OpenSSH format, as ``ssh-keygen -t ecdsa -b 384`` writes it."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    key = ec.generate_private_key(ec.SECP384R1())
    private = directory / name
    write_bytes(private, key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.OpenSSH,
                                           serialization.NoEncryption()))
    private.chmod(0o600)
    write_bytes(private.with_suffix(".pub"), key.public_key().public_bytes(
        serialization.Encoding.OpenSSH, serialization.PublicFormat.OpenSSH) + b"\n")
    return private


class Processes:
    """Processes started by this test, each in its own process group, all stopped by ``stop``."""

    def __init__(self, env: dict[str, str], log_dir: Path) -> None:
        self.env, self.log_dir, self.procs = env, log_dir, {}

    def start(self, name: str, *args: str) -> subprocess.Popen:
        log = open(self.log_dir / f"{name}.log", "wb")  # noqa: SIM115 - closed in stop()
        proc = subprocess.Popen([str(a) for a in args], stdout=log, stderr=subprocess.STDOUT, env=self.env,
                                start_new_session=True, cwd=self.log_dir)
        self.procs[name] = (proc, log)
        return proc

    def log(self, name: str) -> str:
        return (self.log_dir / f"{name}.log").read_text(errors="replace")

    def stop(self) -> None:
        survivors = stop_all([proc for proc, _ in self.procs.values()])
        for _, log in self.procs.values():
            log.close()
        assert not survivors, f"processes left running: {survivors}"


def run(env: dict[str, str], *args: str, timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, env=env, timeout=timeout)


@pytest.fixture
def tls_env(tmp_path):
    """Certificates, keys, a Flower config naming the TLS SuperLink connection, and a run directory."""
    certs = tmp_path / "certs"
    subprocess.run(["bash", str(REPO / "scripts" / "make_test_certs.sh"), str(certs)], check=True,
                   capture_output=True, timeout=60)
    keys = tmp_path / "keys"
    keys.mkdir()
    port = reserve_port()
    flwr_home = tmp_path / "flwr-home"
    write_text(flwr_home / "config.toml",
               f'[superlink]\ndefault = "{CONNECTION}"\n\n[superlink.{CONNECTION}]\n'
               f'address = "127.0.0.1:{port}"\nroot-certificates = "{certs / "ca.crt"}"\n')
    env = {**os.environ, "FLWR_HOME": str(flwr_home), "FLWR_TELEMETRY_ENABLED": "0",
           "FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION": "1", "PATH": f"{BIN}{os.pathsep}{os.environ['PATH']}",
           "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    return {"certs": certs, "keys": keys, "port": port, "env": env, "dir": tmp_path}


def test_make_test_certs_script(tmp_path):
    """A CA and a server certificate signed by it, for loopback plus the extra hosts given; keys private."""
    script = REPO / "scripts" / "make_test_certs.sh"
    result = subprocess.run(["bash", str(script), str(tmp_path / "c"), "10.1.2.3", "fl.example.org"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    c = tmp_path / "c"
    assert sorted(p.name for p in c.iterdir()) == ["ca.crt", "ca.key", "server.key", "server.pem"]
    assert (c / "ca.key").stat().st_mode & 0o077 == 0 and (c / "server.key").stat().st_mode & 0o077 == 0
    verify = subprocess.run(["openssl", "verify", "-CAfile", str(c / "ca.crt"), str(c / "server.pem")],
                            capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    san = subprocess.run(["openssl", "x509", "-in", str(c / "server.pem"), "-noout", "-ext", "subjectAltName"],
                         capture_output=True, text=True, timeout=60).stdout
    for name in ("IP Address:127.0.0.1", "DNS:localhost", "IP Address:10.1.2.3", "DNS:fl.example.org"):
        assert name in san, san
    usage = subprocess.run(["bash", str(script)], capture_output=True, text=True, timeout=60)
    assert usage.returncode == 2 and "make_test_certs.sh DIR" in usage.stdout


@pytest.mark.slow
def test_tls_round_with_two_supernodes_and_intruders_refused(tls_env, small_datasets):
    certs, keys, port, env, tmp = (tls_env[k] for k in ("certs", "keys", "port", "env", "dir"))
    config = load_config("smoke", [f"run.tasks={','.join(TASKS)}", "federation.rounds=1", "run.torch_threads=1"])
    layout = prepare_run_dir(config, tmp / "run")
    source, _ = small_datasets
    for task in TASKS:
        shutil.copytree(source.dataset(task), layout.dataset(task))
    superlink = f"127.0.0.1:{port}"
    procs = Processes(env, tmp)
    try:
        procs.start("superlink", BIN / "flower-superlink", "--ssl-ca-certfile", certs / "ca.crt",
                    "--ssl-certfile", certs / "server.pem", "--ssl-keyfile", certs / "server.key",
                    "--enable-supernode-auth", "--host", "127.0.0.1", "--port", port,
                    "--disable-runtime-dependency-installation")
        deadline = time.monotonic() + 90
        while run(env, BIN / "flwr", "supernode", "ls", CONNECTION, timeout=60).returncode != 0:
            assert procs.procs["superlink"][0].poll() is None, procs.log("superlink")
            assert time.monotonic() < deadline, "the SuperLink did not come up over TLS in 90 s"
            time.sleep(1)

        for i in range(2):
            key = make_key(keys, f"node{i}")
            registered = run(env, BIN / "flwr", "supernode", "register", key.with_suffix(".pub"), CONNECTION,
                             timeout=60)
            assert registered.returncode == 0, registered.stdout + registered.stderr
            procs.start(f"node{i}", BIN / "flower-supernode", "--root-certificates", certs / "ca.crt",
                        "--superlink", superlink, "--port", reserve_port(), "--auth-supernode-private-key", key,
                        "--node-config", f"partition-id={i} num-partitions=2 run-dir='{layout.root}'")
        intruders = {
            "no-ca": procs.start("no-ca", BIN / "flower-supernode", "--superlink", superlink, "--port", reserve_port(),
                                 "--auth-supernode-private-key", make_key(keys, "node0-copy-without-ca"),
                                 "--max-retries", "1", "--max-wait-time", "20",
                                 "--node-config", "partition-id=0 num-partitions=2"),
            "unregistered": procs.start("unregistered", BIN / "flower-supernode", "--root-certificates",
                                        certs / "ca.crt", "--superlink", superlink, "--port", reserve_port(),
                                        "--auth-supernode-private-key", make_key(keys, "rogue"),
                                        "--max-retries", "1", "--max-wait-time", "20",
                                        "--node-config", "partition-id=1 num-partitions=2"),
        }

        result = run(env, BIN / "flwr", "run", REPO, CONNECTION, "--stream", "--run-config",
                     f"run-dir='{layout.root}' method='fdrl'", timeout=400)
        assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
        log = read_json(layout.rounds("fdrl") / "round_0001.json")
        assert log["participants"] == TASKS and not log["excluded"], log
        assert all(layout.encoder("fdrl", t).is_file() for t in TASKS)

        for name, proc in intruders.items():
            assert proc.wait(timeout=120) != 0, f"{name} SuperNode did not give up: {procs.log(name)[-2000:]}"
        assert "CERTIFICATE_VERIFY_FAILED" in procs.log("no-ca")
        assert "Failed to activate SuperNode" in procs.log("unregistered")
        nodes = run(env, BIN / "flwr", "supernode", "ls", CONNECTION, "--format", "json", timeout=60)
        assert nodes.returncode == 0 and nodes.stdout.count('"online"') == 2, nodes.stdout
    finally:
        procs.stop()
