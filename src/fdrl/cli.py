"""The ``fdrl`` command: the only place that prints (rich progress bars, tables, one-line errors)."""

from __future__ import annotations

import argparse
import os
import sys
import time
from contextlib import nullcontext
from pathlib import Path

from fdrl import study
from fdrl.chunks import plan
from fdrl.config import METHODS, PRETRAIN_METHODS, check_method, deviations, format_value, load_config, parse_override
from fdrl.diagnose.files import summary_rows
from fdrl.diagnose.study_tree import diagnose_study, is_study
from fdrl.errors import ConfigError, DataError, FdrlError
from fdrl.evaluation.study_report import PAPER_TABLE, write_study_readme
from fdrl.execution import run_all, run_pretraining, run_training
from fdrl.layout import RunLayout, open_run_dir
from fdrl.pipeline import collect, diagnose, prepare_run_dir, report
from fdrl.preflight import datasets_collected, validate_run
from fdrl.progress import RecordingProgress
from fdrl.study_arms import arm_config, load_study
from fdrl.tracking import TrackOptions, require_wandb, tracked

DEFAULT_OUT = Path("runs/default")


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


def _add_config_options(parser: argparse.ArgumentParser, with_out: bool = True) -> None:
    parser.add_argument("--preset", help="configs/<NAME>.toml: smoke, demo, table2 or paper")
    parser.add_argument("--config", type=Path, help="a TOML config file instead of a preset")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override one config key, e.g. --set rl.total_steps=50000 (repeatable)")
    if with_out:
        parser.add_argument("--out", type=Path, default=None, help=f"run directory (default {DEFAULT_OUT})")


def _add_executor_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--executor", choices=("local", "ray"), default=None,
                        help="local (this machine, default) or ray (one Ray task per method's stage; run.executor)")
    parser.add_argument("--address", default=None, metavar="auto|HOST:PORT",
                        help="the Ray cluster for --executor ray (default: a local Ray for this run; run.address)")
    parser.add_argument("--storage", default=None, metavar="URI",
                        help="where the Ray tasks keep the run's files, e.g. s3://bucket/runs/demo (default: the run "
                        "directory, on a filesystem every node shares; run.storage)")


def _add_track_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--track", action="store_true", help="mirror the TensorBoard scalars and the config to "
                        "Weights & Biases (needs `pip install 'fdrl[track]'`)")
    parser.add_argument("--wandb-project", default="fdrl", help="W&B project (default fdrl)")
    parser.add_argument("--wandb-entity", default=None, help="W&B entity (default: your account's)")
    parser.add_argument("--wandb-name", default=None, help="W&B run name (default RUN_DIR-COMMAND[-METHOD])")
    parser.add_argument("--wandb-mode", choices=("online", "offline"), default=None,
                        help="offline writes the run under WANDB_DIR (default RUN_DIR) without a network, for "
                        "`wandb sync` later (default: WANDB_MODE, else online)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fdrl", description="F-DRL: federated dynamics-aware representation "
                                     "learning for robust multi-task RL on MetaWorld")
    parser.add_argument("--debug", action="store_true", help="show full tracebacks")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("collect", help="collect offline random + expert datasets (Minari) per client")
    _add_config_options(p)

    p = sub.add_parser("pretrain", help="federated representation pretraining (fdrl, fedavg, centralized)")
    _add_config_options(p)
    p.add_argument("--method", default="fdrl", help="fdrl, fedavg or centralized")
    p.add_argument("--engine", choices=("embedded", "flower"), default=None,
                   help="embedded (in-process, default) or flower (Flower simulation engine)")
    p.add_argument("--device", default=None, help="cpu, cuda or auto")
    _add_executor_options(p)
    _add_track_options(p)

    p = sub.add_parser("train", help="downstream TD3 with frozen embeddings (Algorithm 2)")
    _add_config_options(p)
    p.add_argument("--method", default=None, help="one method (default: every method in run.methods)")
    p.add_argument("--device", default=None, help="cpu, cuda or auto")
    _add_executor_options(p)
    _add_track_options(p)

    p = sub.add_parser("report", help="Table 2, Fig. 4 and Fig. 5 from a run directory")
    p.add_argument("run_dir", type=Path, nargs="?", default=None)
    p.add_argument("--out", type=Path, default=None, help="same as RUN_DIR")
    p.add_argument("--study", action="store_true", help="RUN_DIR is a study's results tree (`fdrl study --results`): "
                   "regenerate its README.md and figures from the committed files")
    p.add_argument("--paper", type=Path, default=None,
                   help="the paper's Table 2 as CSV (default results/paper/table2.csv)")

    p = sub.add_parser("diagnose", help="representation health of every pretrained (method, seed, client), held out: "
                       "input scale, spread, F_phi vs trivial, wrong-action loss vs chance, client encoders, weights")
    p.add_argument("run_dir", type=Path, help="a run directory or a committed study laid out as one (results/table2)")
    p.add_argument("--out", type=Path, default=None, help="where to write diagnose.md and its CSVs "
                   "(default RUN_DIR/diagnose)")
    p.add_argument("--data-cache", type=Path, default=None, metavar="DIR",
                   help="where to collect held-out datasets a run directory lacks (default ~/.cache/fdrl/datasets)")

    p = sub.add_parser("study", help="a study in chunks (e.g. --preset table2): run the chunks the committed results "
                       "tree lacks, exporting each as it finishes")
    _add_config_options(p, with_out=False)
    p.add_argument("--out", type=Path, default=None, help="work directory of the chunks' run directories "
                   "(default runs/<preset>)")
    p.add_argument("--results", type=Path, default=None, help="the committed results tree (default results/<preset>)")
    p.add_argument("--only", nargs="+", default=None, metavar="CHUNK",
                   help="run only these chunks: ids or patterns, e.g. pretrain/fdrl 'train/*/drawer-open-v3'")
    p.add_argument("--list", action="store_true",
                   help="list the chunks, their status and how far a started one got in --out, run nothing")
    p.add_argument("--commit", action="store_true", help="after each chunk: git add RESULTS && git commit -m "
                   "'study: chunk <id>' (only RESULTS is committed)")

    p = sub.add_parser("run", help="every stage for every method, skipping what is complete")
    _add_config_options(p)
    p.add_argument("--device", default=None, help="cpu, cuda or auto")
    _add_executor_options(p)
    _add_track_options(p)
    return parser


RUN_SUBDIRS = ("data", "pretrain", "rl", "report", "stages", "tensorboard")
"""The directories fdrl keeps in a run directory (``fdrl.layout.RunLayout``)."""


def _nearest_existing(path: Path) -> Path:
    """``path`` or its nearest ancestor that exists (a dangling symlink counts as existing)."""
    while not os.path.lexists(path) and path != path.parent:
        path = path.parent
    return path


def check_directory(path: Path, flag: str, *, must_exist: bool = False) -> None:
    """A one-line ``ConfigError`` unless ``path`` (the argument ``flag``) is a directory fdrl can write in, or a
    new one it can create (missing parents are created): not a regular file (nor a file above it), not a
    dangling symlink, not without write permission. Spaces and non-ASCII characters are fine."""
    if os.path.islink(path) and not path.exists():
        raise ConfigError(f"{flag} {path} is a symlink to {os.readlink(path)}, which does not exist; create its "
                          f"target or choose another {flag}")
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{flag} {path} is a file, not a directory; choose a directory for {flag}")
    if must_exist and not path.exists():
        return  # the command names what is missing (e.g. "not a run directory")
    existing = _nearest_existing(path)
    if existing != path and not existing.is_dir():
        what = "a symlink whose target does not exist" if os.path.islink(existing) else "a file"
        raise ConfigError(f"{flag} {path}: {existing} is {what}, so the directory cannot be created; choose "
                          f"another {flag}")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ConfigError(f"{flag} {path}: no permission to write in {existing}; choose a directory you can write "
                          f"in, or change its permissions")


def check_run_directory(path: Path, flag: str = "--out", *, must_exist: bool = False) -> None:
    """``check_directory``, and in an existing run directory every path fdrl keeps there of the right kind
    (``config.toml`` a file; data/, pretrain/, rl/, report/, stages/ directories) and writable."""
    check_directory(path, flag, must_exist=must_exist)
    if not path.is_dir():
        return
    config = path / "config.toml"
    if os.path.lexists(config) and not config.is_file():
        raise ConfigError(f"{flag} {path}: {config} is not a regular file; move it away (fdrl keeps the run's "
                          f"config there) or choose another {flag}")
    for name in RUN_SUBDIRS:
        sub = path / name
        if os.path.lexists(sub) and not sub.is_dir():
            raise ConfigError(f"{flag} {path}: {sub} is not a directory; move it away (fdrl keeps its {name} "
                              f"files there) or choose another {flag}")
        if sub.is_dir() and not os.access(sub, os.W_OK | os.X_OK):
            raise ConfigError(f"{flag} {path}: no permission to write in {sub}; change its permissions or choose "
                              f"another {flag}")


def check_input_file(path: Path, flag: str) -> None:
    """A one-line ``ConfigError`` unless ``path`` (the argument ``flag``) is a regular file this process can read."""
    if os.path.islink(path) and not path.exists():
        raise ConfigError(f"{flag} {path} is a symlink to {os.readlink(path)}, which does not exist; fix {flag}")
    if path.is_dir():
        raise ConfigError(f"{flag} {path} is a directory, not a file; name a file for {flag}")
    if not path.exists():
        raise ConfigError(f"{flag} {path} does not exist; name an existing file for {flag}")
    if not os.access(path, os.R_OK):
        raise ConfigError(f"{flag} {path}: no permission to read it; change its permissions or copy it")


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


def _main(args: argparse.Namespace, console, error_console=None) -> int:
    if args.command == "study":
        return _study(args, console)
    if args.command == "report":
        _check_report_paths(args)
    if args.command == "report" and args.study:
        path = write_study_readme(args.run_dir or args.out or DEFAULT_OUT, args.paper or PAPER_TABLE)
        console.print(f"study README written: {path}")
        return 0
    if args.command == "diagnose":
        return _diagnose(args, console)
    if args.command == "report":
        run_dir = args.run_dir or args.out or DEFAULT_OUT
        config, layout = open_run_dir(run_dir)
        with RichProgress(console) as progress:
            path = report(config, layout, progress)
        console.print(f"report written: {path}")
        return 0

    error_console = error_console or console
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
        elif args.command == "pretrain":
            check_method(args.method, PRETRAIN_METHODS, "pretraining")  # before any collection
            collect(config, layout, progress)
            did = run_pretraining(config, layout, args.method, progress)
            console.print(f"pretrained {args.method} in {layout.pretrain_method(args.method)}" if did
                          else f"nothing to do: {args.method} pretraining is complete")
        elif args.command == "train":
            methods = [check_method(args.method, METHODS, "training")] if args.method else config.run.methods
            for method, did, _ in run_training(config, layout, methods, progress):
                console.print(f"trained {method}" if did else f"nothing to do: {method} training is complete")
        elif args.command == "run":
            _print_deviations(console, config)
            summary = run_all(config, layout, progress)
            _print_summary(console, summary)
    console.print(f"done in {time.perf_counter() - start:.1f} s; run directory {layout.root}")
    return 0


def _check_report_paths(args: argparse.Namespace) -> None:
    """`fdrl report`: RUN_DIR (or a study's results tree) a directory it can write its report in, --paper a file."""
    run_dir = args.run_dir or args.out or DEFAULT_OUT
    flag = "RUN_DIR" if args.run_dir else "--out"
    if args.study:
        check_directory(run_dir, flag, must_exist=True)
    else:
        check_run_directory(run_dir, flag, must_exist=True)
    if args.paper is not None:
        check_input_file(args.paper, "--paper")


def _tracking(args: argparse.Namespace, config, layout):
    """With ``--track``: a context that mirrors the command's scalars to a W&B run (``fdrl.tracking``) and
    yields it; else one that yields None."""
    if not getattr(args, "track", False):
        return nullcontext()
    method = getattr(args, "method", None)
    name = args.wandb_name or "-".join([layout.root.name, args.command] + ([method] if method else []))
    return tracked(config, layout, TrackOptions(args.wandb_project, args.wandb_entity, name, args.wandb_mode))


def _study(args: argparse.Namespace, console) -> int:
    """`fdrl study`: list the chunks, or run those the results tree lacks (optionally committing each)."""
    from rich.table import Table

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
        table = Table(title=f"study {name}: {results}", title_justify="left")
        for column in ("chunk", "status", "progress here", "needs"):
            table.add_column(column)
        for chunk in chunks:
            status = study.chunk_status(out, results, chunk)
            progress = study.chunk_progress(out, config, chunk) if status == "started" else ""
            table.add_row(chunk.id, status, progress or "-", ", ".join(chunk.depends) or "-")
        console.print(table)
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


def _diagnose(args: argparse.Namespace, console) -> int:
    """`fdrl diagnose`: write RUN_DIR/diagnose (or --out) and print its verdict summary."""
    from rich.table import Table

    if is_study(args.run_dir):  # a study's results tree or work directory: every pretrained arm, diagnose/<arm>/
        with RichProgress(console) as progress:
            done, waiting = diagnose_study(args.run_dir, args.out, args.data_cache, progress)
        found = [(d.diagnosis, d.paths) for d in done]
    else:
        config, layout = open_run_dir(args.run_dir)
        _set_threads(config.run.torch_threads)
        with RichProgress(console) as progress:
            found, waiting = [diagnose(config, layout, args.out, args.data_cache, progress)], []
    table = Table(title=f"fdrl diagnose {args.run_dir}", title_justify="left")
    for column in ("method", "check", "unhealthy", "verdicts (count)"):
        table.add_column(column)
    for diagnosis, _ in found:
        for r in summary_rows(diagnosis):
            table.add_row(r["method"], r["check"], f"{r['unhealthy']} of {r['of']}", r["verdicts"])
    console.print(table)
    for diagnosis, paths in found:
        console.print(f"{len(diagnosis.clients)} (method, seed, client) pairs in {diagnosis.seconds:.1f} s; written: "
                      f"{paths['markdown']} (and CSVs beside it)", soft_wrap=True)
    for arm, reason in waiting:
        console.print(f"not diagnosed yet: {arm} ({reason})", soft_wrap=True)
    return 0


def _print_summary(console, summary) -> None:
    """The end-of-run table: every stage, whether it ran now or was already complete, its wall time."""
    from rich.table import Table

    table = Table(title="fdrl run", title_justify="left")
    for column in ("stage", "status", "wall time (s)"):
        table.add_column(column, justify="right" if column.startswith("wall") else "left")
    for s in summary.stages:
        table.add_row(s.stage, "ran" if s.ran else "already complete", f"{s.seconds:.1f}")
    console.print(table)
    console.print(summary.message, soft_wrap=True)


def _print_deviations(console, config) -> None:
    """What this run does that the paper does not say (``fdrl.config.deviations``), before it starts."""
    from rich.table import Table

    d = deviations(config)
    if d.differs:
        table = Table(title="deviations from the paper", title_justify="left")
        for column in ("key", "value", "paper", "effect"):
            table.add_column(column)
        for s in d.differs:
            table.add_row(s.key, format_value(s.value), format_value(s.paper),
                          s.effect if s.of_the_method else f"{s.effect} (not a deviation of the method)")
        console.print(table)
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


def main(argv: list[str] | None = None) -> int:
    from rich.console import Console
    from rich.markup import escape

    args = build_parser().parse_args(argv)
    console = Console(stderr=False)
    error_console = Console(stderr=True)
    try:
        return _main(args, console, error_console)
    except FdrlError as exc:
        if args.debug:
            raise
        one_line = str(exc).replace("\r", "\\r").replace("\n", "\\n")  # a value holding a newline stays one line
        error_console.print(f"[bold red]error:[/] {escape(one_line)}", highlight=False, soft_wrap=True)
        return 2
    except KeyboardInterrupt:
        error_console.print("interrupted; rerun the same command to resume")
        return 130
    except ModuleNotFoundError as exc:
        if args.debug or not (exc.name or "").startswith("fdrl"):
            raise
        error_console.print(f"[bold red]error:[/] stage `{args.command}` is not built yet ({exc.name} is missing)",
                            soft_wrap=True)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
