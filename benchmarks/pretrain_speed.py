"""Pretraining speed: the embedded runner at paper size, and Flower's per-round overhead.

1. Embedded, paper-sized: 7 clients x ``--epochs`` (20) local epochs at the default dataset size
   (10 random + 10 expert episodes of 500 steps per client). It times ``--rounds`` rounds of the real
   runner (``run_embedded``) and extrapolates the median round to 100 rounds; beside it, the same
   round with the clients trained one after another (a stack of 1 each): the batching speedup, and
   whether each lone client's reply equals its row of the stack bit for bit; the same rounds split
   over ``federation.embedded_workers`` processes; and each with ``representation.compile`` off (eager)
   or on (the first round then includes the compile; the table's round time is the median).
2. Flower vs embedded, same run, same small settings (7 clients, ``--flower-epochs`` epochs, smoke
   data): the start-up of the simulation and the median extra seconds per round.
3. ``--arms STUDY`` instead: a paper-sized round of each fdrl arm of a study preset (its ``set``) against
   today's defaults, eager, one thread, ABBA order in one process (issue 28's cost target: <= 1.5x).

    python benchmarks/pretrain_speed.py --rounds 3 --setups 1:1:off,1:1:on,1:2:off,1:2:on
    python benchmarks/pretrain_speed.py --arms screening --rounds 3
    # prints tables; datasets are cached in runs/

Measured 2026-12-14, --rounds 3 --skip-flower, this 2-core box under load 4-5 (two learning checks and
other work running; one torch thread; the last two columns in minutes):

| workers | compile | round (s) | round CPU (s) | first round (s) | lone == stack row | 100 rounds | from CPU |
|---|---|---|---|---|---|---|---|
| 1 | off | 15.86 | 10.54 | 14.1 | yes | 26.4 | 17.6 |
| 1 | on  | 10.49 |  6.96 | 22.9 | yes | 17.5 | 11.6 |
| 2 | off | 22.80 |   -   | 27.1 |  -  | 38.0 |  -   |
| 2 | on  | 21.63 |   -   | 50.3 |  -  | 36.0 |  -   |

compile on vs off, same run: 1.51x per round (wall and CPU). After round 1 (1240 Adam steps) compiled
and eager parameters differ by up to 6e-2 and L_state by 0.25%: Adam turns rounding-level gradient
differences into +-lr steps, and the runs drift apart (tests/test_representation_compile.py). Two
workers only pay off on free cores: under this load they were slower. Per step (benchmarks/
representation_throughput.py --synthetic --compiled, 7 clients, CPU ms; load ~2-3 then ~4.5): eager 7.35, 9.31;
compiled 4.51, 6.65 (1.68x, 1.40x); the fp32 matmul floor is ~2.4 ms.

Measured again on a quiet box (load ~1, 04:04-04:07 UTC). Each step form in its own process (the runner with
federation.rounds=2, 20 epochs, one torch thread): eager 10.51 s per round -> 17.5 min for 100 rounds,
compiled 7.56 s -> 12.6 min (1.39x). This script's rows run in ONE process, eager first, and that penalises the
compiled row: --rounds 3 --setups 1:1:off,1:1:on gave 9.68 vs 8.47 s (1.14x), and with one core busy
elsewhere 8.37 vs 10.17 s (0.82x). Compare step forms in separate processes (--setups 1:1:on alone).

Measured 2026-12-14 04:26-04:37 UTC on a quiet box (load ~1), each setup in its own process, --rounds 3:

| workers | compile | round (s) | 100 rounds (min) |
|---|---|---|---|
| 1 | on  | 6.89 | 11.5 |
| 2 | off | 7.05 | 11.7 |
| 2 | on  | 4.88 |  8.1 |

and the whole paper-sized pretraining end to end, `fdrl pretrain --method fdrl` with 2 workers and the
compiled step (today's defaults, embedded_workers = 0 and compile = auto, choose exactly that here):
8 min 28 s wall (505 s in the stage, 15 min 7 s of CPU), against the 10-minute target.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from fdrl.config import TASKS, Config, format_value, load_config
from fdrl.data import load_client_data
from fdrl.federation.client import client_round, create_stack, initial_global
from fdrl.federation.inprocess import run_embedded
from fdrl.federation.protocol import Member
from fdrl.layout import RunLayout
from fdrl.pipeline import collect, prepare_run_dir
from fdrl.progress import NullProgress
from fdrl.representation.step import use_compiled_step
from fdrl.study_arms import load_study


class Clock(NullProgress):
    """Records the wall time and this process's CPU time at each completed round."""

    def __init__(self) -> None:
        self.started = time.perf_counter()
        self.stamps: list[float] = []
        self.cpu: list[float] = []

    def start(self, name: str, total: int | None) -> None:
        self.stamps, self.cpu = [time.perf_counter()], [time.process_time()]

    def advance(self, name: str, n: int = 1) -> None:
        if n:
            self.stamps.append(time.perf_counter())
            self.cpu.append(time.process_time())

    def rounds(self, stamps: list[float] | None = None) -> list[float]:
        stamps = self.stamps if stamps is None else stamps
        return [b - a for a, b in zip(stamps, stamps[1:], strict=False)]


def make_layout(data: Path, out: Path, overrides: list[str]):
    config = load_config(None, overrides)
    layout = prepare_run_dir(config, out)
    for task in config.run.tasks:
        if not layout.dataset(task).exists():
            shutil.copytree(data / task, layout.dataset(task))
    return config, layout


def dataset(cache: Path, overrides: list[str]) -> Path:
    """Collect (once) the datasets that ``overrides`` describe, in a cache folder keyed by what shapes them."""
    config = load_config(None, overrides)
    key = json.dumps([dataclasses.asdict(config.collect), config.run.seed, config.run.episode_steps, config.run.tasks])
    directory = cache / hashlib.sha256(key.encode()).hexdigest()[:12]
    if (directory / "config.toml").is_file():
        (directory / "config.toml").unlink()  # other sections may have changed; the data did not
    layout = prepare_run_dir(config, directory)
    collect(config, layout)
    return layout.data


def timed_rounds(cache: Path, work: Path, overrides: list[str]) -> tuple[Clock, Config, RunLayout]:
    """(clock, config, layout) of the embedded fdrl runner with ``overrides`` on the default datasets."""
    data = dataset(cache / "default", [])
    config, layout = make_layout(data, work / hashlib.sha256(" ".join(overrides).encode()).hexdigest()[:12], overrides)
    clock = Clock()
    run_embedded(config, layout, "fdrl", "cpu", clock)
    return clock, config, layout


def embedded_paper(cache: Path, work: Path, rounds: int, epochs: int, threads: int, workers: int,
                   compile_mode: str, seeds: int = 1) -> dict[str, float]:
    """Time ``rounds`` paper-sized rounds of the embedded runner (``threads`` torch threads, ``workers`` processes,
    ``seeds`` pretraining seeds batched in one job)."""
    torch.set_num_threads(threads)
    overrides = [f"representation.local_epochs={epochs}", f"federation.rounds={rounds}",
                 f"federation.embedded_workers={workers}", f"run.torch_threads={threads}",
                 f"representation.compile={compile_mode}", f"rl.seeds={seeds}", "federation.pretrain_per_seed=true"]
    clock, config, layout = timed_rounds(cache, work, overrides)
    per_round = clock.rounds()

    clients = list(config.run.tasks)
    parts = [load_client_data(layout.dataset(t), t) for t in clients]
    theta0 = {0: initial_global(config)}
    members = [Member(0, c) for c in clients]
    sequential, bitwise, stacked = float("nan"), float("nan"), None
    if workers == 1 and seeds == 1:  # the same-run baseline: one client after another, a stack of 1 each
        compiled = use_compiled_step(config, "embedded", [len(p.train) for p in parts])
        stacked = client_round(create_stack(config, [0] * len(clients), "cpu", compiled), members, parts, theta0, 1,
                               config)
        seconds, alone = [], []
        for member, part in zip(members, parts, strict=True):
            start = time.perf_counter()
            alone += client_round(create_stack(config, [0], "cpu", compiled), [member], [part], theta0, 1, config)
            seconds.append(time.perf_counter() - start)
        sequential = len(clients) * statistics.median(seconds)  # the median skips a stack of 1's compile
        bitwise = float(all(np.array_equal(a.arrays[k], b.arrays[k]) and np.array_equal(a.summary, b.summary)
                            for a, b in zip(alone, stacked, strict=True) for k in a.arrays))
    median = statistics.median(per_round)
    cpu = statistics.median(clock.rounds(clock.cpu)) if workers == 1 else float("nan")  # workers' CPU is not ours
    return {"train_rows": statistics.mean(len(p.train) for p in parts), "round_s": median, "rounds": len(per_round),
            "round_cpu_s": cpu, "paper_cpu_s": 100 * cpu * 20 / epochs,
            "first_round_s": per_round[0], "sequential_round_s": sequential, "paper_s": 100 * median * 20 / epochs,
            "bitwise": bitwise, "replies": stacked}


def flower_overhead(cache: Path, work: Path, rounds: int, epochs: int) -> dict[str, float]:
    from fdrl.federation.flower.simulation import run_simulation

    smoke = ["run.episode_steps=100", "collect.random_episodes=2", "collect.expert_episodes=2"]
    data = dataset(cache / "smoke", smoke)
    overrides = [*smoke, f"representation.local_epochs={epochs}", f"federation.rounds={rounds}",
                 "representation.fingerprint_batches=4"]
    config, layout = make_layout(data, work / "emb-small", overrides)
    emb = Clock()
    run_embedded(config, layout, "fdrl", "cpu", emb)
    config, layout = make_layout(data, work / "flower-small", [*overrides, "federation.engine=flower"])
    flw = Clock()
    start = time.perf_counter()
    run_simulation(config, layout, "fdrl", flw)
    total = time.perf_counter() - start
    emb_round = statistics.median(emb.rounds())
    flw_rounds = flw.rounds()
    later = statistics.median(flw_rounds[1:]) if len(flw_rounds) > 1 else flw_rounds[0]
    return {"embedded_round_s": emb_round, "flower_first_round_s": flw_rounds[0], "flower_round_s": later,
            "flower_startup_s": flw.stamps[0] - flw.started, "flower_total_s": total,
            "overhead_per_round_s": later - emb_round}


def print_paper_table(paper: dict, rounds: int, epochs: int) -> None:
    baseline = next(iter(paper.values()))
    print(f"embedded fdrl, {len(TASKS)} clients x {epochs} epochs, {baseline['train_rows']:.0f} train rows per "
          f"client, median of {rounds} rounds; speed-up vs the first row, same run; CPU: this process's CPU time "
          f"(workers = 1), i.e. the wall time on an otherwise idle core")
    print("| torch threads | workers | compile | seeds | round (s) | round CPU (s) | first round (s) | "
          "one client after another (s) | batching speedup | lone == stack row, bitwise | speed-up vs first row | "
          "100 rounds, extrapolated (min) | 100 rounds from CPU time (min) |"
          "\n|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for (threads, workers, mode, seeds), m in paper.items():
        same = {1.0: "yes", 0.0: "NO"}.get(m["bitwise"], "-")
        print(f"| {threads} | {workers} | {mode} | {seeds} | {m['round_s']:.2f} | {m['round_cpu_s']:.2f} | "
              f"{m['first_round_s']:.1f} | {m['sequential_round_s']:.2f} | "
              f"{m['sequential_round_s'] / m['round_s']:.2f}x | {same} | {baseline['round_s'] / m['round_s']:.2f}x | "
              f"{m['paper_s'] / 60:.1f} | {m['paper_cpu_s'] / 60:.1f} |")
    eager, compiled = paper.get((1, 1, "off", 1)), paper.get((1, 1, "on", 1))
    if eager and compiled:
        pairs = list(zip(eager["replies"], compiled["replies"], strict=True))
        gap = max(float(np.abs(a.arrays[k] - b.arrays[k]).max()) for a, b in pairs for k in a.arrays)
        loss = max(abs(b.losses[-1]["state_total"] / a.losses[-1]["state_total"] - 1) for a, b in pairs)
        print(f"\ncompiled vs eager after round 1 ({len(pairs)} clients x {epochs} epochs): max |shared parameter "
              f"gap| {gap:.2e} (learning rate {load_config(None, []).representation.learning_rate:g}); max relative "
              f"gap of the last epoch's L_state {loss:.2e}")


def arm_rounds(cache: Path, work: Path, study: str, rounds: int, epochs: int) -> list[tuple[str, float, float]]:
    """(arm, median round s, median round CPU s) of today's defaults and of each fdrl arm of the ``study`` preset
    (its ``set`` over the defaults), paper-sized (7 clients x ``epochs`` epochs), one thread, eager, in ABBA
    order (defaults, arms..., arms reversed, defaults) within this process; each arm's median over its rounds of
    both passes."""
    torch.set_num_threads(1)
    arms = {"defaults": []} | {arm.name: [f"{k}={format_value(v)}" for k, v in arm.set]
                                for arm in load_study(study).arms if arm.method == "fdrl" and not arm.as_written}
    base = [f"representation.local_epochs={epochs}", f"federation.rounds={rounds}", "run.torch_threads=1",
            "federation.embedded_workers=1", "representation.compile=off"]
    order = [*arms, *reversed(arms)]
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in arms}
    for visit, name in enumerate(order):
        clock, _, _ = timed_rounds(cache, work / f"{visit}", [*base, *arms[name]])
        times[name] += list(zip(clock.rounds(), clock.rounds(clock.cpu), strict=True))
    return [(name, statistics.median(w for w, _ in t), statistics.median(c for _, c in t)) for name, t in times.items()]


def print_arm_table(rows: list[tuple[str, float, float]], study: str, epochs: int) -> None:
    _, wall0, cpu0 = rows[0]
    print(f"paper-sized pretraining round ({len(TASKS)} clients x {epochs} epochs, 1 thread, eager) of each fdrl arm "
          f"of the {study} preset against today's defaults, same run, ABBA order")
    print("| arm | round (s) | round CPU (s) | wall vs defaults | CPU vs defaults |\n|---|---|---|---|---|")
    for name, wall, cpu in rows:
        print(f"| {name} | {wall:.2f} | {cpu:.2f} | {wall / wall0:.2f}x | {cpu / cpu0:.2f}x |")


def _setup(text: str) -> tuple[int, int, str, int]:
    """THREADS:WORKERS[:COMPILE[:SEEDS]] of ``--setups``."""
    threads, workers, *rest = text.split(":")
    return int(threads), int(workers), rest[0] if rest else "off", int(rest[1]) if len(rest) > 1 else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=3, help="embedded paper-sized rounds to time")
    parser.add_argument("--epochs", type=int, default=20, help="local epochs per round (paper: 20)")
    parser.add_argument("--setups", default="1:1:off,1:1:on,1:2:off,1:2:on",
                        help="THREADS:WORKERS:COMPILE[:SEEDS] to compare (torch threads, federation.embedded_workers, "
                             "representation.compile, pretraining seeds batched in one job)")
    parser.add_argument("--flower-rounds", type=int, default=4)
    parser.add_argument("--flower-epochs", type=int, default=1)
    parser.add_argument("--cache", type=Path, default=Path("runs/bench-pretrain"), help="collected datasets")
    parser.add_argument("--skip-flower", action="store_true")
    parser.add_argument("--skip-paper", action="store_true", help="only the Flower vs embedded comparison")
    parser.add_argument("--arms", default="", help="instead: a study preset (e.g. screening); time a round of each of "
                        "its fdrl arms against today's defaults (issue 28's cost target: at most 1.5x)")
    args = parser.parse_args(argv)
    if args.arms:
        with tempfile.TemporaryDirectory(prefix="fdrl-bench-") as tmp:
            rows = arm_rounds(args.cache, Path(tmp), args.arms, args.rounds, args.epochs)
        print_arm_table(rows, args.arms, args.epochs)
        return 0
    with tempfile.TemporaryDirectory(prefix="fdrl-bench-") as tmp:
        setups = [_setup(x) for x in args.setups.split(",")] if not args.skip_paper else []
        paper = {(t, w, c, k): embedded_paper(args.cache, Path(tmp), args.rounds, args.epochs, t, w, c, k)
                 for t, w, c, k in setups}
        torch.set_num_threads(1)
        flower = None if args.skip_flower else flower_overhead(args.cache, Path(tmp), args.flower_rounds,
                                                               args.flower_epochs)
    if paper:
        print_paper_table(paper, args.rounds, args.epochs)
    if flower:
        print(f"\nFlower simulation vs embedded (1 thread), {len(TASKS)} clients x {args.flower_epochs} epoch(s), "
              f"smoke data, {args.flower_rounds} rounds")
        print("| measure | seconds |\n|---|---|")
        for key, value in flower.items():
            print(f"| {key} | {value:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
