"""The train stages of several methods at once: one worker process per method, one per CPU core.

Each method is its own batched trainer with its own checkpoint, seeds and files, so running methods
side by side changes no result; it only uses the cores that one trainer (one torch thread) leaves idle.
``rl.parallel_methods`` = 0 (auto) runs one worker per usable core, at most one per method, on the CPU;
1 runs the methods one after another in this process. Workers report progress through a queue (the
CLI still owns the output), and their TensorBoard scalars too where this process mirrors them
(``fdrl.live.mirrored``, e.g. to W&B; ``run_reporting``, which the Ray executor's tasks use too), and die with
this process (``fdrl.workers.WorkerPool``).
"""

from __future__ import annotations

import multiprocessing
import queue
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_EXCEPTION, wait

from fdrl import live
from fdrl.config import Config
from fdrl.layout import RunLayout
from fdrl.progress import Progress
from fdrl.workers import WorkerPool, usable_cores

TrainStage = Callable[[Config, RunLayout, str, Progress], bool]
"""``pipeline.train_stage`` (or ``pretrain_stage``): one method's stage here; returns whether it did work."""


def parallel_methods(config: Config, methods: int, device: str) -> int:
    """Worker processes for ``methods`` train stages: ``rl.parallel_methods``, or for 0 (auto) one per core."""
    wanted = config.rl.parallel_methods
    if wanted == 0:
        wanted = usable_cores() if str(device).startswith("cpu") else 1
    return max(1, min(wanted, methods))


def train_methods(train: TrainStage, config: Config, layout: RunLayout, methods: Sequence[str], device: str,
                  progress: Progress) -> list[tuple[str, bool, float]]:
    """Run ``train`` for every method, in parallel workers where ``parallel_methods`` allows.

    Returns ``(method, did work, wall seconds)`` in the order of ``methods``. The first failing method's
    error is raised at once: the other workers are killed and methods not yet started are cancelled (a
    rerun resumes every method from its own last checkpoint, written atomically).
    """
    workers = parallel_methods(config, len(methods), device)
    if workers == 1:
        results = []
        for method in methods:
            start = time.perf_counter()
            results.append((method, train(config, layout, method, progress), time.perf_counter() - start))
        return results
    context = multiprocessing.get_context("spawn")
    events = context.Queue()
    relay = threading.Thread(target=relay_events, args=(events, progress), daemon=True, name="fdrl-progress-relay")
    relay.start()
    clean = False
    try:
        with WorkerPool(workers, initializer=_init_worker, initargs=(config.run.torch_threads or 1, events,
                                                                         live.mirrored())) as pool:
            futures = [pool.submit(_train_one, train, config, layout, m) for m in methods]
            done, _ = wait(futures, return_when=FIRST_EXCEPTION)
            failed = [f for f in futures if f in done and f.exception() is not None]
            if failed:  # stop the other methods now (they resume from their checkpoints on a rerun)
                for future in futures:
                    future.cancel()
                pool.kill()
                raise failed[0].exception()
            results = [(m, *f.result()) for m, f in zip(methods, futures, strict=True)]
        clean = True  # every worker exited on its own: its events are in the queue, before the sentinel
        return results
    finally:
        events.put(None)
        # after a clean exit wait for the relay to replay every event (however busy the machine); after a
        # kill a worker may have died mid-put, so do not wait on the queue for long
        relay.join(timeout=None if clean else 5)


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


_EVENTS, _MIRROR = None, False
"""This worker's progress queue and whether to relay its scalars (set by ``_init_worker``)."""


def _init_worker(threads: int, events, mirror: bool) -> None:
    global _EVENTS, _MIRROR
    import torch

    torch.set_num_threads(threads)
    _EVENTS, _MIRROR = events, mirror


def _train_one(train: TrainStage, config: Config, layout: RunLayout, method: str) -> tuple[bool, float]:
    return run_reporting(train, config, layout, method, _EVENTS, _MIRROR)


def run_reporting(stage: TrainStage, config: Config, layout: RunLayout, method: str, events,
                  mirror: bool = False) -> tuple[bool, float]:
    """In a worker (a process of this pool or a Ray task): one method's stage with its progress calls sent
    through ``events``, and with ``mirror`` (the caller's ``live.mirrored()``) every TensorBoard scalar it logs
    too, for the caller's mirrors (e.g. W&B); ``(did work, wall seconds)``. The relay ends with the stage (a Ray
    worker process serves later tasks)."""
    progress = QueueProgress(events)
    relay = _queue_mirror(events) if mirror else None
    if relay is not None:
        live.add_mirror(relay)
    start = time.perf_counter()
    try:
        return stage(config, layout, method, progress), time.perf_counter() - start
    finally:
        progress.flush()
        if relay is not None:
            live.remove_mirror(relay)


def _queue_mirror(events) -> live.Mirror:
    """A ``fdrl.live`` mirror that sends each ``log_scalars`` call through ``events`` (``relay_events`` replays it
    to the main process's mirrors)."""
    def send(directory, step: int, scalars: dict[str, float]) -> None:
        events.put(("scalars", str(directory), step, scalars))
    return send


def relay_events(events, progress: Progress) -> None:
    """Main process: replay the workers' progress calls and mirrored scalars until the ``None`` sentinel."""
    while True:
        try:
            event = events.get(timeout=1.0)
        except queue.Empty:
            continue
        if event is None:
            return
        kind, *args = event
        if kind == "scalars":
            live.mirror_scalars(*args)
        else:
            getattr(progress, kind)(*args)
