"""Who runs the pipeline's stages (``fdrl.pipeline``): this machine or Ray, as ``run.executor`` says.

``local``: the stages in this process, the train stages of several methods at once in worker processes where
``rl.parallel_methods`` allows (``train_methods``); ``ray``: each method's pretraining and each method's training
as one Ray task (``fdrl.ray_executor``). Results are identical for either. The CLI and the study runner call these
functions; they never print.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_EXCEPTION, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from fdrl.config import METHODS, PRETRAIN_METHODS, Config, check_method
from fdrl.devices import resolve_device
from fdrl.evaluation.report import report_is_current
from fdrl.layout import RunLayout
from fdrl.pipeline import collect, diagnose, diagnose_is_current, pretrain_stage, report, train_stage
from fdrl.preflight import datasets_collected, validate_run
from fdrl.progress import NULL_PROGRESS, Progress
from fdrl.ray_executor import ray_session, run_stages
from fdrl.workers import WorkerPool, timed_stage, usable_cores, worker_died


def run_pretraining(config: Config, layout: RunLayout, method: str, progress: Progress = NULL_PROGRESS) -> bool:
    """Federated (or pooled) representation pretraining for ``method``, here or (``run.executor = ray``) as a Ray
    task; returns False if already complete."""
    check_method(method, PRETRAIN_METHODS, "pretraining")
    if config.run.executor == "ray":
        return _on_ray(config, layout, [method], [], progress)[0][1]
    return pretrain_stage(config, layout, method, progress)


def run_training(config: Config, layout: RunLayout, methods: Sequence[str],
                 progress: Progress = NULL_PROGRESS) -> list[tuple[str, bool, float]]:
    """Downstream TD3 for every (task, seed) of every method of ``methods``: as Ray tasks (``run.executor =
    ray``), else several at once where ``rl.parallel_methods`` allows (``train_methods``); ``(method, did work,
    wall seconds)`` per method, in order (did work: False if already complete)."""
    for method in methods:
        check_method(method, METHODS, "training")
    if config.run.executor == "ray":
        done = {stage: (did, seconds) for stage, did, seconds in _on_ray(config, layout, [], methods, progress)}
        return [(m, *done[f"train/{m}"]) for m in methods]
    return train_methods(train_stage, config, layout, methods, str(resolve_device(config.run.device)), progress)


def train_methods(train: Callable[..., bool], config: Config, layout: RunLayout, methods: Sequence[str],
                  device: str, progress: Progress) -> list[tuple[str, bool, float]]:
    """``train`` (``pipeline.train_stage``) for every method, one method per worker process (``rl.parallel_methods``;
    0 = auto: one per usable core, at most one per method, on the CPU; 1: one after another in this process).

    Each method is its own batched trainer with its own checkpoint, seeds and files, so side by side changes no
    result. Returns ``(method, did work, wall seconds)`` in order. The first failing method's error is raised at
    once: the other workers are killed, methods not yet started cancelled (a rerun resumes each from its own last
    checkpoint, written atomically); a worker that died is a one-line ``TrainingError``.
    """
    wanted = config.rl.parallel_methods or (usable_cores() if device.startswith("cpu") else 1)
    workers = max(1, min(wanted, len(methods)))
    with WorkerPool(0 if workers == 1 else workers, config.run.torch_threads or 1, progress=progress) as pool:
        futures = [pool.submit(timed_stage, train, config, layout, m) for m in methods]
        done, _ = wait(futures, return_when=FIRST_EXCEPTION)
        failed = [f for f in futures if f in done and f.exception() is not None]
        if failed:
            for future in futures:
                future.cancel()
            pool.kill()
            error = failed[0].exception()
            if isinstance(error, BrokenProcessPool):
                raise worker_died(f"training {', '.join(methods)} in {workers} worker processes "
                                  f"(rl.parallel_methods; 1 trains them in this process)") from error
            raise error
        return [(m, *f.result()) for m, f in zip(methods, futures, strict=True)]


def _on_ray(config: Config, layout: RunLayout, pretrain: Sequence[str], train: Sequence[str],
            progress: Progress) -> list[tuple[str, bool, float]]:
    """``fdrl.ray_executor.run_stages`` in a Ray session of its own: ``(stage, did work, seconds)`` per task."""
    with ray_session(config):
        return list(run_stages(config, layout, pretrain, train, progress))


@dataclass(frozen=True)
class StageResult:
    """One step of ``run_all``: its name, whether it did work now, and its wall time in this call."""

    stage: str
    ran: bool
    seconds: float


@dataclass
class RunSummary:
    """What ``run_all`` did, step by step (the CLI prints it as a table), and where the report is."""

    stages: list[StageResult] = field(default_factory=list)
    report: Path | None = None

    @property
    def ran(self) -> list[str]:
        return [s.stage for s in self.stages if s.ran]

    @property
    def message(self) -> str:
        if not self.ran:
            return f"nothing to do: every stage is complete and the report is current ({self.report})"
        return f"ran {', '.join(self.ran)}; report at {self.report}"

    def __str__(self) -> str:
        return self.message


def run_all(config: Config, layout: RunLayout, progress: Progress = NULL_PROGRESS) -> RunSummary:
    """Every stage for every method in ``config.run.methods``: collect, pretrain (fdrl, fedavg, centralized),
    diagnose (``fdrl diagnose`` of the pretrained encoders, when they changed), train (all methods), report. Skips
    what is complete, resumes what was interrupted (each stage resumes from its own files), and rewrites the report
    only if an input changed since it was written. With ``run.executor = ray`` the pretrain and train stages are Ray
    tasks (``fdrl.ray_executor``), reported in the order they finish; collect, diagnose and report run here."""
    # e.g. cuda without a GPU: one ConfigError before anything is collected
    validate_run(config, "run", collected=datasets_collected(config, layout))
    steps: list[tuple[str, Callable[[], bool]]] = [("collect", lambda: bool(collect(config, layout, progress)))]
    steps += [(f"pretrain/{m}", partial(run_pretraining, config, layout, m, progress))
              for m in config.run.methods if m in PRETRAIN_METHODS]
    methods = list(config.run.methods)
    summary = RunSummary()

    def diagnose_if_stale() -> bool:
        if not any(m in PRETRAIN_METHODS for m in methods) or diagnose_is_current(layout):
            return False
        diagnose(config, layout, progress=progress)
        return True

    def write_report_if_stale() -> bool:
        if report_is_current(layout):
            summary.report = layout.report / "index.html"
            return False
        summary.report = report(config, layout, progress)
        return True

    total = len(steps) + len(methods) + 2
    progress.start("run: all stages", total)

    def finished(name: str, did: bool, seconds: float) -> None:
        summary.stages.append(StageResult(name, did, seconds))
        progress.info(f"[{len(summary.stages)}/{total}] {name}: "
                      + (f"done in {seconds:.1f} s" if did else "already complete"))
        progress.advance("run: all stages")

    def run_step(name: str, step: Callable[[], bool]) -> None:
        start = time.perf_counter()
        finished(name, step(), time.perf_counter() - start)

    if config.run.executor == "ray":  # collect here, then every pretraining and training as Ray tasks
        with ray_session(config):  # a bad address stops the run before anything is collected
            run_step(*steps[0])
            pretrain_methods = [m for m in methods if m in PRETRAIN_METHODS]
            for stage, did, seconds in run_stages(config, layout, pretrain_methods, methods, progress):
                finished(stage, did, seconds)  # in the order the tasks finish
        run_step("diagnose", diagnose_if_stale)
    else:
        for name, step in steps:
            run_step(name, step)
        run_step("diagnose", diagnose_if_stale)  # the representations' health, before any RL
        for method, did, seconds in run_training(config, layout, methods, progress):  # several methods at once
            finished(f"train/{method}", did, seconds)
    run_step("report", write_report_if_stale)
    return summary
