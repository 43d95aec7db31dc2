"""Stage orchestration over one run directory: collect -> pretrain -> train -> report.

Each stage reads and writes only files in the run directory (``fdrl.layout``), skips work that is
already complete and resumes what was interrupted. The stages run here, in this process, and know nothing of who
runs them: ``fdrl.execution`` runs them where ``run.executor`` says (worker processes of this machine, or Ray tasks
of ``fdrl.ray_executor``). They never print.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path

from fdrl.config import METHODS, PRETRAIN_METHODS, Config, check_method, config_changes, load_config, to_toml
from fdrl.data import collect_client, dataset_complete
from fdrl.diagnose.files import write_diagnosis
from fdrl.diagnose.run_dir import diagnose as diagnose_run
from fdrl.errors import ConfigError
from fdrl.evaluation import report as report_module
from fdrl.federation.stage import pretrain_encoders
from fdrl.io import exclusive_lock, read_json, write_json, write_text
from fdrl.layout import RunLayout
from fdrl.progress import NULL_PROGRESS, Progress
from fdrl.rl.stage import train_agents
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


def pretrain_stage(config: Config, layout: RunLayout, method: str, progress: Progress = NULL_PROGRESS) -> bool:
    """Federated (or pooled) representation pretraining of ``method`` (``fdrl.federation.stage``), timed under
    ``pretrain/<method>``; returns False if already complete."""
    check_method(method, PRETRAIN_METHODS, "pretraining")
    return _timed(layout, f"pretrain/{method}", lambda: pretrain_encoders(config, layout, method, progress))


def train_stage(config: Config, layout: RunLayout, method: str, progress: Progress = NULL_PROGRESS) -> bool:
    """Downstream TD3 for every (task, seed) agent of ``method`` (``fdrl.rl.stage``), timed under
    ``train/<method>``; returns False if already complete."""
    check_method(method, METHODS, "training")
    return _timed(layout, f"train/{method}", lambda: train_agents(config, layout, method, progress))


def report(config: Config, layout: RunLayout, progress: Progress = NULL_PROGRESS) -> Path:
    """Write ``report/index.md`` and ``report/index.html`` from whatever the run directory holds."""
    clock = StageClock()
    path = report_module.write_report(config, layout, progress)
    clock.record(layout, "report", accumulate=False)  # the latest report's time
    return path


def diagnose(config: Config, layout: RunLayout, out: Path | None = None, cache: Path | None = None,
             progress: Progress = NULL_PROGRESS):
    """``fdrl diagnose``: the representation health of every pretrained (method, seed, client), written to
    ``out`` (default ``RUN_DIR/diagnose``); returns the ``Diagnosis`` and the written paths."""
    clock = StageClock()
    diagnosis = diagnose_run(config, layout, cache, progress)
    paths = write_diagnosis(diagnosis, out or layout.diagnose, layout.root)
    if out is None:
        write_text(layout.stage_marker("diagnose"), diagnose_inputs(layout) + "\n")
        clock.record(layout, "diagnose", accumulate=False)
    return diagnosis, paths


def diagnose_inputs(layout: RunLayout) -> str:
    """A hash of the files ``diagnose`` reads in the run directory (encoder files and round logs)."""
    return report_module.files_fingerprint(layout.root, [*layout.root.glob("pretrain/*/seed*/encoders/*.safetensors"),
                                           *layout.root.glob("pretrain/*/seed*/rounds/round_*.json")])


def diagnose_is_current(layout: RunLayout) -> bool:
    """True when ``RUN_DIR/diagnose`` was written from the run's current encoders and round logs."""
    marker = layout.stage_marker("diagnose")
    return marker.is_file() and marker.read_text().strip() == diagnose_inputs(layout)
