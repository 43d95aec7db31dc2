"""Worker processes: how many cores this process may use, and worker pools that die with their parent; what a
stage costs (CPU time of a process and its finished workers) and where it ran."""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import platform
import resource
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def cpu_seconds() -> float:
    """CPU time of this process (all threads) plus its finished children (worker processes)."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def machine() -> dict:
    """Where this process runs: cores (all, and usable by it), CPU model, platform."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu_count": os.cpu_count(), "usable_cores": usable_cores(), "cpu": model,
            "platform": platform.platform(), "python": platform.python_version()}


PR_SET_PDEATHSIG = 1
"""prctl option (linux/prctl.h): the signal this process gets when its parent dies."""


def watch_parent(parent: int, poll_s: float = 0.5) -> None:
    """End this process when ``parent`` dies (a SIGKILLed main process must not leave workers running).

    On Linux the kernel sends SIGKILL (``prctl(PR_SET_PDEATHSIG)``); elsewhere a daemon thread polls
    ``os.getppid()``. Either way a parent that died before the watch started is caught too.
    """
    armed = False
    if sys.platform.startswith("linux"):
        try:
            armed = ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
        except (OSError, AttributeError):
            armed = False
    if os.getppid() != parent:
        os._exit(1)
    if not armed:
        threading.Thread(target=_poll_parent, args=(parent, poll_s), daemon=True, name="fdrl-parent-watch").start()


def _poll_parent(parent: int, poll_s: float) -> None:
    while os.getppid() == parent:
        time.sleep(poll_s)
    os._exit(1)


class WorkerPool(ProcessPoolExecutor):
    """A ``ProcessPoolExecutor`` of spawned workers that die with this process and that ``kill`` can SIGKILL.

    Each worker arms ``watch_parent`` and reports its pid (through a queue) before ``initializer`` runs;
    ``kill`` SIGKILLs this process's live children (``multiprocessing.active_children``) among those pids,
    so a pid reused by an unrelated process after a worker exited is never signalled.
    """

    def __init__(self, workers: int, initializer: Callable[..., None] | None = None, initargs: tuple = ()) -> None:
        context = multiprocessing.get_context("spawn")
        self.worker_pids: set[int] = set()
        self.pid_reports = context.SimpleQueue()
        super().__init__(workers, mp_context=context, initializer=_start_worker,
                         initargs=(os.getpid(), self.pid_reports, initializer, tuple(initargs)))

    def kill(self) -> None:
        """SIGKILL every worker that has started (a task running in it ends with it; pending ones stay queued)."""
        while not self.pid_reports.empty():
            self.worker_pids.add(self.pid_reports.get())
        for process in multiprocessing.active_children():
            if process.pid in self.worker_pids:
                process.kill()


def _start_worker(parent: int, pid_reports, initializer: Callable[..., None] | None, initargs: tuple) -> None:
    watch_parent(parent)
    pid_reports.put(os.getpid())
    if initializer is not None:
        initializer(*initargs)
