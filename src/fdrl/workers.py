"""Worker processes of this machine: the cores this process may use, one pool of spawned workers that die with their
parent (the embedded engine's client groups and the train stages of several methods), the relay of their progress
calls (the Ray executor's tasks use it too), and what a stage costs (CPU time) and where it ran."""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import platform
import queue
import resource
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

from fdrl import live
from fdrl.errors import TrainingError
from fdrl.progress import NULL_PROGRESS, Progress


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
    with suppress(OSError, StopIteration):
        model = next(line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                     if line.startswith("model name"))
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


class QueueProgress:
    """A ``Progress`` in a worker: forwards every call to the main process, advances batched per 0.2 s."""

    def __init__(self, events) -> None:
        self.events, self.pending, self.last = events, {}, time.monotonic()

    def start(self, name: str, total: int | None) -> None:
        self.flush()
        self.events.put(("start", name, total))

    def advance(self, name: str, n: int = 1) -> None:
        self.pending[name] = self.pending.get(name, 0) + n
        if time.monotonic() - self.last > 0.2:
            self.flush()

    def info(self, message: str) -> None:
        self.flush()
        self.events.put(("info", message))

    def flush(self) -> None:
        for name, n in self.pending.items():
            self.events.put(("advance", name, n))
        self.pending, self.last = {}, time.monotonic()


@contextmanager
def reporting(events, mirror: bool) -> Iterator[QueueProgress]:
    """In a worker (of a ``WorkerPool`` or a Ray task): a ``Progress`` that sends every call through ``events``, and
    with ``mirror`` (the main process's ``live.mirrored()``) every TensorBoard scalar this process logs meanwhile,
    for the main process's mirrors (e.g. W&B); ``Relay`` replays both there."""
    progress = QueueProgress(events)

    def send(directory, step: int, scalars: dict[str, float]) -> None:
        events.put(("scalars", str(directory), step, scalars))

    if mirror:
        live.add_mirror(send)
    try:
        yield progress
    finally:
        progress.flush()
        if mirror:
            live.remove_mirror(send)


class Relay:
    """In the main process: a thread replaying the progress calls and scalars that workers send through ``events``
    (``reporting``) to ``progress`` and this process's mirrors, until ``stop``."""

    def __init__(self, events, progress: Progress) -> None:
        self.events = events
        self.thread = threading.Thread(target=self._replay, args=(progress,), daemon=True, name="fdrl-relay")
        self.thread.start()

    def _replay(self, progress: Progress) -> None:
        while True:
            try:
                event = self.events.get(timeout=1.0)
            except queue.Empty:
                continue
            if event is None:
                return
            kind, *args = event
            if kind == "scalars":
                live.mirror_scalars(*args)
            else:
                getattr(progress, kind)(*args)

    def stop(self, clean: bool) -> None:
        """After a clean end wait until every event is replayed (however busy the machine); after a failure a worker
        may have died mid-put, so do not wait long on the queue."""
        self.events.put(None)
        self.thread.join(timeout=None if clean else 5)


def worker_died(doing: str) -> TrainingError:
    """The one-line error of a worker process that died (killed from outside: a signal, or the kernel out of memory)
    while ``doing``; raise it from the ``BrokenProcessPool``."""
    return TrainingError(f"a worker process died while {doing} (killed from outside, e.g. by the kernel out of "
                         f"memory); rerun the same command to resume from the last checkpoint")


def timed_stage(progress: Progress, stage: Callable[..., bool], config, layout, method: str) -> tuple[bool, float]:
    """``stage(config, layout, method, progress)`` (a pipeline stage): whether it did work, and its wall seconds."""
    start = time.perf_counter()
    return stage(config, layout, method, progress), time.perf_counter() - start


class WorkerPool:
    """``workers`` spawned processes of ``threads`` torch threads each that die with this process (also when it is
    SIGKILLed); with 0 workers, this process itself.

    ``submit(fn, *args)`` runs ``fn(held, *args)`` in a worker and returns its future (with 0 workers at once, here:
    its error is raised here). ``held`` is the worker's own ``make(*args)``, made as the worker starts (an embedded
    client group; an error of ``make`` is raised by each task, with 0 workers by the constructor), or without
    ``make`` a ``Progress`` whose calls reach ``progress`` (the train stages of several methods). ``kill`` SIGKILLs
    the started workers: a task running in one ends with it, pending ones stay queued.
    """

    def __init__(self, workers: int, threads: int = 1, make: Callable[..., Any] | None = None, args: tuple = (),
                 progress: Progress = NULL_PROGRESS) -> None:
        self.executor = self.relay = None
        if workers == 0:
            self.held = progress if make is None else make(*args)
            return
        context = multiprocessing.get_context("spawn")
        events = context.Queue() if make is None else None
        self.worker_pids: set[int] = set()
        self.pid_reports = context.SimpleQueue()
        self.executor = ProcessPoolExecutor(workers, mp_context=context, initializer=_start_worker, initargs=(
            os.getpid(), self.pid_reports, threads, make, tuple(args), events, live.mirrored()))
        if events is not None:
            self.relay = Relay(events, progress)

    def submit(self, fn: Callable[..., Any], *args) -> Future:
        if self.executor is not None:
            return self.executor.submit(_run, fn, args)
        future: Future = Future()
        future.set_result(fn(self.held, *args))
        return future

    def processes(self) -> list[multiprocessing.process.BaseProcess]:
        """The live worker processes (each reports its pid as it starts: a reused pid is never taken for one)."""
        if self.executor is None:
            return []
        while not self.pid_reports.empty():
            self.worker_pids.add(self.pid_reports.get())
        return [p for p in multiprocessing.active_children() if p.pid in self.worker_pids]

    def kill(self) -> None:
        for process in self.processes():
            process.kill()

    def close(self, clean: bool = True) -> None:
        """Cancel pending tasks, wait for the workers to end and (``clean``: all of them) for their progress calls."""
        if self.executor is not None:
            self.executor.shutdown(wait=True, cancel_futures=True)
        if self.relay is not None:
            self.relay.stop(clean)

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, kind, *_) -> None:
        self.close(clean=kind is None)


_HELD: Any = None
_EVENTS, _MIRROR = None, False
"""This worker's ``make(*args)``, or its pool's progress queue and whether to relay scalars (``_start_worker``)."""


def _start_worker(parent: int, pid_reports, threads: int, make, args: tuple, events, mirror: bool) -> None:
    global _HELD, _EVENTS, _MIRROR
    watch_parent(parent)
    pid_reports.put(os.getpid())
    import torch  # (here: the environment workers of fdrl.rl.vecenv import this module, not torch)

    torch.set_num_threads(threads)
    _EVENTS, _MIRROR = events, mirror
    if make is not None:
        try:
            _HELD = make(*args)
        except Exception as exc:  # (raised by each task: an error in the initializer would break the pool)
            _HELD = _Failed(exc)


class _Failed:
    """A worker's ``make(*args)`` that raised ``error``."""

    def __init__(self, error: Exception) -> None:
        self.error = error


def _run(fn: Callable[..., Any], args: tuple):
    if isinstance(_HELD, _Failed):
        raise _HELD.error
    if _EVENTS is None:
        return fn(_HELD, *args)
    with reporting(_EVENTS, _MIRROR) as progress:
        return fn(progress, *args)
