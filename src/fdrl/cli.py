"""The ``fdrl`` command line: its parser, and ``main``, which hands each command to the module that does it
(``COMMANDS``, imported only then, so ``fdrl --help`` loads no torch) and turns an ``FdrlError`` into one line."""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from fdrl.errors import FdrlError
from fdrl.paths import DEFAULT_OUT

COMMANDS = {"collect": "stage", "pretrain": "stage", "train": "stage", "run": "stage", "report": "report_command",
            "diagnose": "diagnose_command", "study": "study_command"}
"""Each command's function in ``fdrl.commands``: ``(args, console, error_console) -> exit status``."""


def _add_config_options(parser: argparse.ArgumentParser, with_out: bool = True) -> None:
    parser.add_argument("--preset", help="configs/<NAME>.toml: smoke, demo, table2 or paper")
    parser.add_argument("--config", type=Path, help="a TOML config file instead of a preset")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override one config key, e.g. --set rl.total_steps=50000 (repeatable)")
    if with_out:
        parser.add_argument("--out", type=Path, default=None, help=f"run directory (default {DEFAULT_OUT})")


def _add_stage_options(parser: argparse.ArgumentParser) -> None:
    """The options of the commands that pretrain or train: device, executor, tracking."""
    parser.add_argument("--device", default=None, help="cpu, cuda or auto")
    parser.add_argument("--executor", choices=("local", "ray"), default=None,
                        help="local (this machine, default) or ray (one Ray task per method's stage; run.executor)")
    parser.add_argument("--address", default=None, metavar="auto|HOST:PORT",
                        help="the Ray cluster for --executor ray (default: a local Ray for this run; run.address)")
    parser.add_argument("--storage", default=None, metavar="URI",
                        help="where the Ray tasks keep the run's files, e.g. s3://bucket/runs/demo (default: the run "
                        "directory, on a filesystem every node shares; run.storage)")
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
    _add_stage_options(p)

    p = sub.add_parser("train", help="downstream TD3 with frozen embeddings (Algorithm 2)")
    _add_config_options(p)
    p.add_argument("--method", default=None, help="one method (default: every method in run.methods)")
    _add_stage_options(p)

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
    _add_stage_options(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)  # --help and usage errors exit here, before rich or any stage loads
    from rich.console import Console
    from rich.markup import escape

    console = Console(stderr=False)
    error_console = Console(stderr=True)
    try:
        command = getattr(importlib.import_module("fdrl.commands"), COMMANDS[args.command])
        return command(args, console, error_console)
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
