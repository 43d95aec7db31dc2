"""Stage orchestration over one run directory: collect -> pretrain -> train -> report.

Each stage reads and writes only files in the run directory (``fdrl.layout``), skips work that is
already complete and resumes what was interrupted. The CLI calls these functions; they never print.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from functools import partial
from pathlib import Path

from fdrl.config import (
    METHODS,
    PRETRAIN_METHODS,
    Config,
    check_method,
    config_changes,
    load_config,
    read_toml,
    to_toml,
)
from fdrl.data import collect_client, dataset_complete
from fdrl.devices import resolve_device
from fdrl.errors import ConfigError, DataError
from fdrl.io import exclusive_lock, read_json, write_json, write_text
from fdrl.layout import RunLayout
from fdrl.progress import NULL_PROGRESS, Progress
from fdrl.workers import cpu_seconds, machine


def prepare_run_dir(config: Config, out: Path, progress: Progress = NULL_PROGRESS) -> RunLayout:
    """Create ``out`` (if needed) and save the resolved config; on an existing run directory, compare it with the
    stored one key by key (``fdrl.config.config_changes``).

    A ``result`` key that differs is a one-line ``ConfigError`` (nothing is written). ``execution`` and ``report``
    keys may differ silently, ``rounding`` keys with one warning through ``progress.info``; then ``config.toml``
    takes this invocation's values and ``stages/invocations.json`` records what changed.
    """
    layout = RunLayout(Path(out))
    if not layout.config.is_file():
        write_text(layout.config, to_toml(config))
        return layout
    stored = load_config(file=layout.config)
    changes = config_changes(stored, config)
    refused = [c for c in changes if c.effect == "result"]
    if refused:
        shown = "; ".join(map(str, refused[:3])) + (f"; and {len(refused) - 3} more" if len(refused) > 3 else "")
        raise ConfigError(f"run directory {out} was created with a different config ({shown}); rerun with the same "
                          f"options to resume, or choose a new --out")
    if not changes:
        return layout
    rounding = [c for c in changes if c.effect == "rounding"]
    if rounding:
        progress.info(f"warning: {'; '.join(map(str, rounding))} in {out}: the stages that run now give results "
                      f"equal to an uninterrupted run's only to float rounding")
    with exclusive_lock(layout.root / "stages" / ".invocations.lock"):
        path = layout.root / "stages" / "invocations.json"
        invocations = read_json(path) if path.is_file() else []
        invocations.append({"time": datetime.now(UTC).isoformat(timespec="seconds"),
                            "changed": {c.key: {"old": c.old, "new": c.new, "effect": c.effect} for c in changes}})
        write_json(path, invocations)
        write_text(layout.config, to_toml(config))
    return layout


def open_run_dir(out: Path) -> tuple[Config, RunLayout]:
    """The config and layout of an existing run directory (for stages run on their own)."""
    layout = RunLayout(Path(out))
    if not layout.config.is_file():
        raise DataError(f"{out} is not a run directory (no config.toml); create it with `fdrl collect` or `fdrl run`")
    read_toml(layout.config)
    return load_config(file=layout.config), layout


def record_stage_time(layout: RunLayout, stage: str, seconds: float, accumulate: bool = True,
                      cpu_s: float | None = None) -> None:
    """Accumulate (or, ``accumulate=False``, replace) the wall time of a stage in ``stages/timing.json``; with
    ``cpu_s`` (``fdrl.workers.cpu_seconds`` over the stage) also its CPU time in ``stages/cost.json``, beside the
    1-minute load average and the machine at its end (on a shared machine wall time alone says little)."""
    stages = layout.root / "stages"
    with exclusive_lock(stages / ".timing.lock"):  # train stages of several methods run at once
        path = stages / "timing.json"
        timing = read_json(path) if path.is_file() else {}
        timing[stage] = (timing.get(stage, 0.0) if accumulate else 0.0) + seconds
        write_json(path, timing)
        if cpu_s is None:
            return
        path = stages / "cost.json"
        cost = read_json(path) if path.is_file() else {}
        before = cost.get(stage, {}).get("cpu_s", 0.0) if accumulate else 0.0
        m = machine()
        cost[stage] = {"cpu_s": before + cpu_s, "load_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
                       "machine": f"{m['usable_cores']}/{m['cpu_count']} cores, {m['cpu']}"}
        write_json(path, cost)


class StageClock:
    """Wall and CPU time since it was made: ``record`` adds them to a stage's entries (``record_stage_time``)."""

    def __init__(self) -> None:
        self.wall0, self.cpu0 = time.perf_counter(), cpu_seconds()

    def record(self, layout: RunLayout, stage: str, accumulate: bool = True) -> float:
        """Record the stage's wall and CPU time so far; returns the wall seconds."""
        wall = time.perf_counter() - self.wall0
        record_stage_time(layout, stage, wall, accumulate, cpu_seconds() - self.cpu0)
        return wall


def collect(config: Config, layout: RunLayout, progress: Progress = NULL_PROGRESS,
            tasks: Sequence[str] | None = None) -> list[str]:
    """Collect the dataset of every task of ``tasks`` (default ``run.tasks``) that is not complete yet; returns
    the tasks collected now. A task's dataset depends only on ``run.seed`` and the task (``fdrl.data.client_seed``),
    so a subset equals those tasks' datasets in a collection of all."""
    done_now = []
    clock = StageClock()
    for task in config.run.tasks if tasks is None else tasks:
        directory = layout.dataset(task)
        if dataset_complete(directory):
            continue
        collect_client(task, config.collect, config.run.seed, directory, config.run.episode_steps, progress)
        done_now.append(task)
    if done_now:
        clock.record(layout, "collect")
    return done_now


def _timed(layout: RunLayout, stage: str, run) -> bool:
    """Run one stage step; when it did work, add its wall and CPU time under ``stage`` (``record_stage_time``)."""
    clock = StageClock()
    did = run()
    if did:
        clock.record(layout, stage)
    return did


def pretrain(config: Config, layout: RunLayout, method: str, progress: Progress = NULL_PROGRESS) -> bool:
    """Federated (or pooled) representation pretraining for ``method``, here or (``run.executor = ray``) as a Ray
    task; returns False if already complete."""
    check_method(method, PRETRAIN_METHODS, "pretraining")
    if config.run.executor == "ray":
        return _on_ray(config, layout, [method], [], progress)[0][1]
    return pretrain_local(config, layout, method, progress)


def pretrain_local(config: Config, layout: RunLayout, method: str, progress: Progress = NULL_PROGRESS) -> bool:
    """``pretrain`` in this process (what a Ray task runs)."""
    check_method(method, PRETRAIN_METHODS, "pretraining")
    from fdrl.federation import stage

    return _timed(layout, f"pretrain/{method}", lambda: stage.pretrain(config, layout, method, progress))


def train(config: Config, layout: RunLayout, method: str, progress: Progress = NULL_PROGRESS) -> bool:
    """Downstream TD3 for every (task, seed) of ``method``, here or (``run.executor = ray``) as a Ray task;
    returns False if already complete."""
    return train_all(config, layout, [method], progress)[0][1]


def train_local(config: Config, layout: RunLayout, method: str, progress: Progress = NULL_PROGRESS) -> bool:
    """``train`` of one method in this process (what a method worker and a Ray task run)."""
    check_method(method, METHODS, "training")
    from fdrl.rl import stage

    return _timed(layout, f"train/{method}", lambda: stage.train(config, layout, method, progress))


def train_all(config: Config, layout: RunLayout, methods: Sequence[str],
              progress: Progress = NULL_PROGRESS) -> list[tuple[str, bool, float]]:
    """``train`` for every method: as Ray tasks (``run.executor = ray``), else several at once where
    ``rl.parallel_methods`` allows (``fdrl.rl.parallel``); ``(method, did work, wall seconds)`` per method, in
    order."""
    for method in methods:
        check_method(method, METHODS, "training")
    if config.run.executor == "ray":
        done = {stage: (did, seconds) for stage, did, seconds in _on_ray(config, layout, [], methods, progress)}
        return [(m, *done[f"train/{m}"]) for m in methods]
    from fdrl.rl.parallel import train_methods

    return train_methods(train_local, config, layout, methods, str(resolve_device(config.run.device)), progress)


def _on_ray(config: Config, layout: RunLayout, pretrain: Sequence[str], train: Sequence[str],
            progress: Progress) -> list[tuple[str, bool, float]]:
    """``fdrl.ray_executor.run_stages`` in a Ray session of its own: ``(stage, did work, seconds)`` per task."""
    from fdrl.ray_executor import ray_session, run_stages

    with ray_session(config):
        return list(run_stages(config, layout, pretrain, train, progress))


def report(config: Config, layout: RunLayout, progress: Progress = NULL_PROGRESS) -> Path:
    """Write ``report/index.md`` and ``report/index.html`` from whatever the run directory holds."""
    from fdrl.evaluation import report as report_module

    clock = StageClock()
    path = report_module.write_report(config, layout, progress)
    clock.record(layout, "report", accumulate=False)  # the latest report's time
    return path


def diagnose(config: Config, layout: RunLayout, out: Path | None = None, cache: Path | None = None,
             progress: Progress = NULL_PROGRESS):
    """``fdrl diagnose``: the representation health of every pretrained (method, seed, client), written to
    ``out`` (default ``RUN_DIR/diagnose``); returns the ``Diagnosis`` and the written paths."""
    from fdrl.diagnose.files import write_diagnosis
    from fdrl.diagnose.run_dir import diagnose as diagnose_run

    clock = StageClock()
    diagnosis = diagnose_run(config, layout, cache, progress)
    paths = write_diagnosis(diagnosis, out or layout.diagnose, layout.root)
    if out is None:
        write_text(layout.stage_marker("diagnose"), diagnose_inputs(layout) + "\n")
        clock.record(layout, "diagnose", accumulate=False)
    return diagnosis, paths


def diagnose_inputs(layout: RunLayout) -> str:
    """A hash of the files ``diagnose`` reads in the run directory (encoder files and round logs)."""
    from fdrl.evaluation.report import files_fingerprint

    return files_fingerprint(layout.root, [*layout.root.glob("pretrain/*/seed*/encoders/*.safetensors"),
                                           *layout.root.glob("pretrain/*/seed*/rounds/round_*.json")])


def diagnose_is_current(layout: RunLayout) -> bool:
    """True when ``RUN_DIR/diagnose`` was written from the run's current encoders and round logs."""
    marker = layout.stage_marker("diagnose")
    return marker.is_file() and marker.read_text().strip() == diagnose_inputs(layout)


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
    from fdrl.evaluation.report import report_is_current

    resolve_device(config.run.device)  # cuda without a GPU: one ConfigError before anything is collected
    steps: list[tuple[str, Callable[[], bool]]] = [("collect", lambda: bool(collect(config, layout, progress)))]
    steps += [(f"pretrain/{m}", partial(pretrain, config, layout, m, progress))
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
        from fdrl.ray_executor import ray_session, run_stages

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
        for method, did, seconds in train_all(config, layout, methods, progress):  # several methods at once
            finished(f"train/{method}", did, seconds)
    run_step("report", write_report_if_stale)
    return summary
