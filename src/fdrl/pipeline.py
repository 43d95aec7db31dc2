"""Stage orchestration over one run directory: collect -> pretrain -> train -> report.

Each stage reads and writes only files in the run directory (``fdrl.layout``), skips work that is
already complete and resumes what was interrupted. The CLI calls these functions; they never print.
"""

from __future__ import annotations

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


def record_stage_time(layout: RunLayout, stage: str, seconds: float, accumulate: bool = True) -> None:
    """Accumulate (or, ``accumulate=False``, replace) the wall time of a stage in ``stages/timing.json``."""
    path = layout.root / "stages" / "timing.json"
    with exclusive_lock(path.with_name(".timing.lock")):  # train stages of several methods run at once
        timing = read_json(path) if path.is_file() else {}
        timing[stage] = (timing.get(stage, 0.0) if accumulate else 0.0) + seconds
        write_json(path, timing)


def collect(config: Config, layout: RunLayout, progress: Progress = NULL_PROGRESS,
            tasks: Sequence[str] | None = None) -> list[str]:
    """Collect the dataset of every task of ``tasks`` (default ``run.tasks``) that is not complete yet; returns
    the tasks collected now. A task's dataset depends only on ``run.seed`` and the task (``fdrl.data.client_seed``),
    so a subset equals those tasks' datasets in a collection of all."""
    done_now = []
    start = time.perf_counter()
    for task in config.run.tasks if tasks is None else tasks:
        directory = layout.dataset(task)
        if dataset_complete(directory):
            continue
        collect_client(task, config.collect, config.run.seed, directory, config.run.episode_steps, progress)
        done_now.append(task)
    if done_now:
        record_stage_time(layout, "collect", time.perf_counter() - start)
    return done_now


def _timed(layout: RunLayout, stage: str, run) -> bool:
    """Run one stage step; when it did work, add its wall time to ``stages/timing.json`` under ``stage``."""
    start = time.perf_counter()
    did = run()
    if did:
        record_stage_time(layout, stage, time.perf_counter() - start)
    return did


def pretrain(config: Config, layout: RunLayout, method: str, progress: Progress = NULL_PROGRESS) -> bool:
    """Federated (or pooled) representation pretraining for ``method``; returns False if already complete."""
    check_method(method, PRETRAIN_METHODS, "pretraining")
    from fdrl.federation import stage

    return _timed(layout, f"pretrain/{method}", lambda: stage.pretrain(config, layout, method, progress))


def train(config: Config, layout: RunLayout, method: str, progress: Progress = NULL_PROGRESS) -> bool:
    """Downstream TD3 for every (task, seed) of ``method``; returns False if already complete."""
    check_method(method, METHODS, "training")
    from fdrl.rl import stage

    return _timed(layout, f"train/{method}", lambda: stage.train(config, layout, method, progress))


def train_all(config: Config, layout: RunLayout, methods: Sequence[str],
              progress: Progress = NULL_PROGRESS) -> list[tuple[str, bool, float]]:
    """``train`` for every method, several at once where ``rl.parallel_methods`` allows (``fdrl.rl.parallel``);
    ``(method, did work, wall seconds)`` per method, in order."""
    for method in methods:
        check_method(method, METHODS, "training")
    from fdrl.rl.parallel import train_methods

    return train_methods(train, config, layout, methods, str(resolve_device(config.run.device)), progress)


def report(config: Config, layout: RunLayout, progress: Progress = NULL_PROGRESS) -> Path:
    """Write ``report/index.md`` and ``report/index.html`` from whatever the run directory holds."""
    from fdrl.evaluation import report as report_module

    start = time.perf_counter()
    path = report_module.write_report(config, layout, progress)
    record_stage_time(layout, "report", time.perf_counter() - start, accumulate=False)  # the latest report's time
    return path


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
    train (all methods), report. Skips what is complete, resumes what was interrupted (each stage resumes
    from its own files), and rewrites the report only if an input changed since it was written."""
    from fdrl.evaluation.report import report_is_current

    resolve_device(config.run.device)  # cuda without a GPU: one ConfigError before anything is collected
    steps: list[tuple[str, Callable[[], bool]]] = [("collect", lambda: bool(collect(config, layout, progress)))]
    steps += [(f"pretrain/{m}", partial(pretrain, config, layout, m, progress))
              for m in config.run.methods if m in PRETRAIN_METHODS]
    methods = list(config.run.methods)
    summary = RunSummary()

    def write_report_if_stale() -> bool:
        if report_is_current(layout):
            summary.report = layout.report / "index.html"
            return False
        summary.report = report(config, layout, progress)
        return True

    total = len(steps) + len(methods) + 1
    progress.start("run: all stages", total)

    def finished(name: str, did: bool, seconds: float) -> None:
        summary.stages.append(StageResult(name, did, seconds))
        progress.info(f"[{len(summary.stages)}/{total}] {name}: "
                      + (f"done in {seconds:.1f} s" if did else "already complete"))
        progress.advance("run: all stages")

    for name, step in steps:
        start = time.perf_counter()
        finished(name, step(), time.perf_counter() - start)
    for method, did, seconds in train_all(config, layout, methods, progress):  # several methods at once
        finished(f"train/{method}", did, seconds)
    start = time.perf_counter()
    finished("report", write_report_if_stale(), time.perf_counter() - start)
    return summary
