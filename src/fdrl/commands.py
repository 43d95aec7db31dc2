"""What each ``fdrl`` command does (``fdrl.cli`` parses the command line and dispatches here): rich progress bars,
tables and the stages, the only place besides ``fdrl.cli`` that prints."""

from __future__ import annotations

import argparse
import os
import time
from contextlib import nullcontext
from pathlib import Path

from fdrl import study
from fdrl.chunks import plan
from fdrl.config import METHODS, PRETRAIN_METHODS, check_method, deviations, format_value, load_config, parse_override
from fdrl.diagnose.files import summary_rows
from fdrl.diagnose.study_tree import diagnose_study, is_study
from fdrl.errors import ConfigError, DataError
from fdrl.evaluation.study_report import PAPER_TABLE, write_study_readme
from fdrl.evaluation.tables import Cells, deviation_cells
from fdrl.execution import run_all, run_pretraining, run_training
from fdrl.layout import RunLayout, open_run_dir
from fdrl.paths import DEFAULT_OUT, check_directory, check_input_file, check_run_directory
from fdrl.pipeline import collect, diagnose, prepare_run_dir, report
from fdrl.preflight import datasets_collected, validate_run
from fdrl.progress import RecordingProgress
from fdrl.study_arms import arm_config, load_study
from fdrl.tracking import TrackOptions, require_wandb, tracked


class RichProgress:
    """Renders library progress calls as rich progress bars and status lines."""

    def __init__(self, console) -> None:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.console = console
        self.bars = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                             TimeElapsedColumn(), console=console, transient=False)
        self.tasks: dict[str, int] = {}

    def __enter__(self) -> RichProgress:
        self.bars.start()
        return self

    def __exit__(self, *exc) -> None:
        self.bars.stop()

    def start(self, name: str, total: int | None) -> None:
        if name in self.tasks:
            self.bars.reset(self.tasks[name], total=total)
        else:
            self.tasks[name] = self.bars.add_task(name, total=total)

    def advance(self, name: str, n: int = 1) -> None:
        if name not in self.tasks:
            self.start(name, None)
        self.bars.advance(self.tasks[name], n)

    def info(self, message: str) -> None:
        self.bars.console.print(message)


def _command_methods(args: argparse.Namespace) -> list[str] | None:
    """The methods the command pretrains or trains, checked (``None`` = every method in ``run.methods``)."""
    if args.command == "collect":
        return []
    if args.command == "pretrain":
        return [check_method(args.method, PRETRAIN_METHODS, "pretraining")]
    if args.command == "train" and args.method:
        return [check_method(args.method, METHODS, "training")]
    return None


def _resolve(args: argparse.Namespace, warn) -> tuple:
    """The command's config and run directory. On an existing run directory the options apply on top of its
    ``config.toml`` unless ``--preset``/``--config`` is given. A command that trains checks ``run.device`` before
    anything is written (``cuda`` without a GPU stops here, before any collection); ``collect`` uses no device."""
    out = args.out or DEFAULT_OUT
    check_run_directory(out, "--out" if args.out else f"--out (default {DEFAULT_OUT})")
    if args.config is not None:
        check_input_file(args.config, "--config")
    methods = _command_methods(args)
    extra = dict(parse_override(item) for item in args.overrides)  # then the flags, which win over --set
    for key, flag in (("federation.engine", "engine"), ("run.device", "device"), ("run.executor", "executor"),
                      ("run.address", "address"), ("run.storage", "storage")):
        if getattr(args, flag, None) is not None:
            extra[key] = getattr(args, flag)
    existing = (out / "config.toml").is_file()
    if args.preset is None and args.config is None and not extra and existing:
        config, layout = open_run_dir(out)
        validate_run(config, args.command, methods, collected=datasets_collected(config, layout))
        return config, layout
    if args.command == "train" and args.preset is None and args.config is None and not existing:
        raise DataError(f"{out} is not a run directory (no config.toml); check --out, or create it with "
                        f"`fdrl pretrain` / `fdrl run` (or pass --preset to train raw/local from scratch)")
    on_stored = args.preset is None and args.config is None and existing
    config = load_config(args.preset, extra, file=out / "config.toml" if on_stored else args.config)
    validate_run(config, args.command, methods,  # every check the config allows, before anything is written
                 collected=datasets_collected(config, RunLayout(out)))
    recorder = RecordingProgress()
    layout = prepare_run_dir(config, out, recorder)
    for message in recorder.messages:
        warn(message)
    return config, layout


def report_command(args: argparse.Namespace, console, error_console) -> int:
    """`fdrl report`: a run directory's report, or (--study) a study results tree's README and figures."""
    run_dir = _checked_report_dir(args)
    if args.study:
        console.print(f"study README written: {write_study_readme(run_dir, args.paper or PAPER_TABLE)}")
        return 0
    config, layout = open_run_dir(run_dir)
    with RichProgress(console) as progress:
        path = report(config, layout, progress)
    console.print(f"report written: {path}")
    return 0


def stage(args: argparse.Namespace, console, error_console) -> int:
    """`fdrl collect`, `pretrain`, `train` and `run`: the stages over one run directory."""
    if getattr(args, "track", False):
        require_wandb()  # before the run directory is written
    config, layout = _resolve(args, lambda message: error_console.print(message, highlight=False, soft_wrap=True,
                                                                        markup=False))
    _set_threads(config.run.torch_threads)
    start = time.perf_counter()
    with RichProgress(console) as progress, _tracking(args, config, layout) as run:
        if run is not None:
            console.print(f"tracking: W&B run {run.name} ({run.settings.mode}) in {run.dir}", soft_wrap=True)
        if args.command == "collect":
            done = collect(config, layout, progress)
            console.print(f"collected {len(done)} dataset(s) in {layout.data}" if done
                          else f"nothing to do: every dataset in {layout.data} is complete")
        elif args.command == "pretrain":  # (_resolve checked the method before any collection)
            collect(config, layout, progress)
            did = run_pretraining(config, layout, args.method, progress)
            console.print(f"pretrained {args.method} in {layout.pretrain_method(args.method)}" if did
                          else f"nothing to do: {args.method} pretraining is complete")
        elif args.command == "train":
            for method, did, _ in run_training(config, layout, _command_methods(args) or config.run.methods, progress):
                console.print(f"trained {method}" if did else f"nothing to do: {method} training is complete")
        elif args.command == "run":
            _print_deviations(console, config)
            summary = run_all(config, layout, progress)
            _print_summary(console, summary)
    console.print(f"done in {time.perf_counter() - start:.1f} s; run directory {layout.root}")
    return 0


def _checked_report_dir(args: argparse.Namespace) -> Path:
    """`fdrl report`'s RUN_DIR (or a study's results tree), checked to be a directory it can write its report in;
    --paper checked to be a file."""
    run_dir = args.run_dir or args.out or DEFAULT_OUT
    flag = "RUN_DIR" if args.run_dir else "--out"
    if args.study:
        check_directory(run_dir, flag, must_exist=True)
    else:
        check_run_directory(run_dir, flag, must_exist=True)
    if args.paper is not None:
        check_input_file(args.paper, "--paper")
    return run_dir


def _tracking(args: argparse.Namespace, config, layout):
    """With ``--track``: a context that mirrors the command's scalars to a W&B run (``fdrl.tracking``) and
    yields it; else one that yields None."""
    if not getattr(args, "track", False):
        return nullcontext()
    method = getattr(args, "method", None)
    name = args.wandb_name or "-".join([layout.root.name, args.command] + ([method] if method else []))
    return tracked(config, layout, TrackOptions(args.wandb_project, args.wandb_entity, name, args.wandb_mode))


def study_command(args: argparse.Namespace, console, error_console) -> int:
    """`fdrl study`: list the chunks, or run those the results tree lacks (optionally committing each)."""
    if args.preset is None and (args.out is None or args.results is None):
        raise ConfigError("fdrl study needs --preset (e.g. table2), or --out and --results with --config")
    name = args.preset or "study"
    out = args.out or Path("runs") / name
    results = args.results or Path("results") / name
    check_directory(out, "--out" if args.out else f"--out (default {out})")
    check_directory(results, "--results" if args.results else f"--results (default {results})")
    if args.config is not None:
        check_input_file(args.config, "--config")
    config = load_study(args.preset, list(args.overrides), file=args.config)  # a config, or a study with arms
    chunks = study.select(plan(config), args.only)
    if args.list:
        rows = []
        for chunk in chunks:
            status = study.chunk_status(out, results, chunk)
            progress = study.chunk_progress(out, config, chunk) if status == "started" else ""
            rows.append([chunk.id, status, progress or "-", ", ".join(chunk.depends) or "-"])
        _print_table(console, f"study {name}: {results}", (["chunk", "status", "progress here", "needs"], rows))
        return 0
    for arm in config.arms:
        validate_run(arm_config(config, arm), "run")
    _set_threads(config.config.run.torch_threads)

    def committed(chunk) -> None:
        if args.commit:
            commit = study.commit_results(results, f"study: chunk {chunk.id}")
            console.print(f"committed {chunk.id}: {commit or 'nothing changed'}")

    def show_outcome(outcome) -> None:
        if outcome.ran:
            console.print(f"chunk {outcome.chunk.id}: done in {outcome.seconds / 60:.1f} min, exported to {results}")
        else:
            console.print(f"chunk {outcome.chunk.id}: skipped, {outcome.reason}")

    with RichProgress(console) as progress:
        outcomes = study.run_study(config, out, results, args.only, progress, on_chunk=show_outcome,
                                   after_export=committed)
    ran = [o.chunk.id for o in outcomes if o.ran]
    waiting = [o.chunk.id for o in outcomes if not o.ran and o.reason != "committed"]
    skipped = f" ({', '.join(waiting)})" if waiting else ""
    console.print(f"ran {len(ran)} chunk(s); {len(waiting)} not run now{skipped}; README: {results / 'README.md'}",
                  soft_wrap=True)
    return 0


def diagnose_command(args: argparse.Namespace, console, error_console) -> int:
    """`fdrl diagnose`: write RUN_DIR/diagnose (or --out; a study tree: diagnose/<arm>/) and print its verdicts."""
    if is_study(args.run_dir):  # a study's results tree or work directory: every pretrained arm, diagnose/<arm>/
        with RichProgress(console) as progress:
            done, waiting = diagnose_study(args.run_dir, args.out, args.data_cache, progress)
        found = [(d.diagnosis, d.paths) for d in done]
    else:
        config, layout = open_run_dir(args.run_dir)
        _set_threads(config.run.torch_threads)
        with RichProgress(console) as progress:
            found, waiting = [diagnose(config, layout, args.out, args.data_cache, progress)], []
    _print_table(console, f"fdrl diagnose {args.run_dir}", (
        ["method", "check", "unhealthy", "verdicts (count)"],
        [[r["method"], r["check"], f"{r['unhealthy']} of {r['of']}", r["verdicts"]]
         for diagnosis, _ in found for r in summary_rows(diagnosis)]))
    for diagnosis, paths in found:
        console.print(f"{len(diagnosis.clients)} (method, seed, client) pairs in {diagnosis.seconds:.1f} s; written: "
                      f"{paths['markdown']} (and CSVs beside it)", soft_wrap=True)
    for arm, reason in waiting:
        console.print(f"not diagnosed yet: {arm} ({reason})", soft_wrap=True)
    return 0


def _print_table(console, title: str, cells: Cells, right: tuple[str, ...] = ()) -> None:
    """``cells`` (header, rows) as a rich table; the columns named in ``right`` right-justified."""
    from rich.table import Table

    table = Table(title=title, title_justify="left")
    for column in cells[0]:
        table.add_column(column, justify="right" if column in right else "left")
    for row in cells[1]:
        table.add_row(*row)
    console.print(table)


def _print_summary(console, summary) -> None:
    """The end-of-run table: every stage, whether it ran now or was already complete, its wall time."""
    rows = [[s.stage, "ran" if s.ran else "already complete", f"{s.seconds:.1f}"] for s in summary.stages]
    _print_table(console, "fdrl run", (["stage", "status", "wall time (s)"], rows), right=("wall time (s)",))
    console.print(summary.message, soft_wrap=True)


def _print_deviations(console, config) -> None:
    """What this run does that the paper does not say (``fdrl.config.deviations``), before it starts."""
    d = deviations(config)
    if d.differs:
        _print_table(console, "deviations from the paper", deviation_cells(d.differs, with_paper=True))
    else:
        console.print("deviations from the paper: none (every value the paper states is in force)")
    method_open = [s for s in d.open if s.of_the_method]
    console.print(f"values the paper leaves open ({len(method_open)}; source ours/literature/inferred, "
                  "docs/hyperparameters.md): " + ", ".join(f"{s.key}={format_value(s.value)} ({s.source})"
                                                          for s in method_open), soft_wrap=True, highlight=False)
    console.print(f"not listed: {len(d.open) - len(method_open)} open keys with effect execution/rounding/report, "
                  "which never change results", highlight=False)


def _set_threads(threads: int) -> None:
    import torch

    torch.set_num_threads(threads if threads > 0 else max(os.cpu_count() or 1, 1))
