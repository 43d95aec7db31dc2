"""Processes for loopback Flower tests: free ports, waiting for a listener, stopping a whole process tree.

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


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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


def descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (from /proc), so detached children are stopped too."""
    parents: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            parents.setdefault(ppid, []).append(int(entry.name))
    found, todo = set(), [pid]
    while todo:
        for child in parents.get(todo.pop(), []):
            if child not in found:
                found.add(child)
                todo.append(child)
    return found


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.exists() and stat.read_text().rsplit(")", 1)[1].split()[0] == "Z")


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
