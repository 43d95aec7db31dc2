"""Processes for loopback Flower tests: reserved ports, waiting for a listener, stopping a process tree.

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

_HELD: list[socket.socket] = []
"""The sockets that hold this test process's reserved ports (bound, never listening) while the process runs."""


def reserve_port() -> int:
    """A loopback TCP port for a server the test starts, held until the server takes it (and afterwards).

    The kernel picks the port (bind to port 0, read it back) and this process keeps that socket bound, not listening,
    with ``SO_REUSEADDR``: no other process's ``bind(0)`` or outgoing connection is given the port meanwhile, and a
    server that binds it with ``SO_REUSEADDR`` too (asyncio's default, so uvicorn's: Flower's SuperLink and SuperNode
    HTTP APIs) takes it and listens. Nothing is released and bound again later, so there is no window for a race.
    """
    held = socket.socket()
    held.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    held.bind(("127.0.0.1", 0))
    _HELD.append(held)
    return held.getsockname()[1]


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
