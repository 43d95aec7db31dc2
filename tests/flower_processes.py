"""Processes for loopback Flower tests: reserved free ports, waiting for a listener, stopping a process tree.

Flower's SuperLink and SuperNodes start detached children (``flower-superexec``, ClientApp and
ServerApp processes), so stopping only the process group is not enough: ``stop_all`` also signals
every descendant it found under each started process and reports any survivor.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

_RESERVED: dict[int, object] = {}
"""Ports this test process holds (their lock files stay open, so the locks last as long as the process)."""


def _ephemeral_range() -> tuple[int, int]:
    try:
        low, high = map(int, Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
        return low, high
    except (OSError, ValueError):
        return 32768, 60999


def free_port(low: int = 20000, high: int = 32000) -> int:
    """A loopback TCP port for a server the test starts, chosen so that nothing else takes it before the server binds.

    Binding port 0 and releasing it (the usual trick) leaves a race: the kernel may hand that ephemeral port to any
    other process's ``bind(0)`` or outgoing connection before the server binds it. Ports here come from outside the
    kernel's ephemeral range (``ip_local_port_range``), which the kernel never hands out on its own; other test
    sessions on the machine (parallel suites) skip a port one of them holds an ``flock`` on; and the port must be
    free to bind now.
    """
    import fcntl
    import random
    import tempfile

    ephemeral = _ephemeral_range()
    locks = Path(tempfile.gettempdir()) / "fdrl-test-ports"
    locks.mkdir(exist_ok=True)
    candidates = [port for port in range(low, high) if not ephemeral[0] <= port <= ephemeral[1]
                  and port not in _RESERVED]
    random.shuffle(candidates)
    for port in candidates[:500]:
        fh = open(locks / f"{port}.lock", "w")  # noqa: SIM115 - kept open: the lock lasts while this process runs
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            continue
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                fcntl.flock(fh, fcntl.LOCK_UN)
                fh.close()
                continue
        _RESERVED[port] = fh
        return port
    raise RuntimeError(f"no free loopback port in {low}-{high} outside the ephemeral range {ephemeral}")


def wait_for_port(port: int, process: subprocess.Popen, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"process {process.args[0]} exited with {process.returncode} before listening")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.5)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout} s")


def proc_stat(pid: int) -> list[str] | None:
    """The fields of ``/proc/<pid>/stat`` after the command name (state, ppid, pgrp, session, ...), or None."""
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def _all_stats() -> dict[int, list[str]]:
    return {int(p.name): s for p in Path("/proc").iterdir() if p.name.isdigit() and (s := proc_stat(int(p.name)))}


def _below(roots: set[int], stats: dict[int, list[str]]) -> set[int]:
    """Every process whose chain of parents reaches one of ``roots`` (``roots`` excluded)."""
    found: set[int] = set()
    frontier = set(roots)
    while frontier:
        frontier = {pid for pid, s in stats.items() if int(s[1]) in frontier} - found - roots
        found |= frontier
    return found


def descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (from /proc), so detached children are stopped too."""
    return _below({pid}, _all_stats())


def process_tree(root: int) -> set[int]:
    """``root``, its descendants and every process of its session (re-parented orphans included)."""
    stats = _all_stats()
    tree = {pid for pid, s in stats.items() if int(s[3]) == root} | {root}
    return tree | _below(tree, stats)


def alive(pid: int) -> bool:
    stat = proc_stat(pid)
    return stat is not None and stat[0] != "Z"


def send(pid: int, sig: int, group: bool = False) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        (os.killpg if group else os.kill)(pid, sig)


def stop_all(processes: list[subprocess.Popen]) -> set[int]:
    """SIGTERM each process group and every descendant, then SIGKILL what is left; returns the survivors."""
    pids = set()
    for p in processes:
        pids |= {p.pid} | descendants(p.pid)
    for p in processes:
        send(p.pid, signal.SIGTERM, group=True)
    for pid in pids:
        send(pid, signal.SIGTERM)
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and any(alive(pid) for pid in pids):
        for p in processes:
            p.poll()
        time.sleep(0.3)
    for pid in pids:
        if alive(pid):
            send(pid, signal.SIGKILL)
    for p in processes:
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.wait(timeout=10)
    time.sleep(0.5)
    return {pid for pid in pids if alive(pid)}
