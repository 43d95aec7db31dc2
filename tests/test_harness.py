"""The test suite's own helpers for real processes: reserved loopback ports."""

from __future__ import annotations

import socket
import subprocess
import sys

from tests.conftest import REPO
from tests.flower_processes import _ephemeral_range, free_port


def test_free_ports_are_outside_the_ephemeral_range_bindable_and_held_against_other_sessions():
    low, high = _ephemeral_range()
    ports = [free_port() for _ in range(3)]
    assert len(set(ports)) == 3 and not any(low <= p <= high for p in ports)
    for port in ports:
        with socket.socket() as s:
            s.bind(("127.0.0.1", port))  # free to bind now
    # another test session (a process of its own) asking for exactly a port this one holds gets none
    child = f"from tests.flower_processes import free_port\nfree_port(low={ports[0]}, high={ports[0] + 1})"
    got = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert got.returncode == 1 and f"no free loopback port in {ports[0]}-{ports[0] + 1}" in got.stderr, got.stderr
