"""Throughput of local representation learning: naive per-client loop vs the batched ClientStack.

    .venv/bin/python benchmarks/representation_throughput.py [--threads 1] [--repeats 3] [--synthetic] [--compiled]
        [--options]

Data: one client's default-sized dataset (10 random + 10 noisy-expert episodes of 500 steps of
drawer-open-v3, 80/20 split by episode, ~8k training transitions), given to every client of the
stack (``--synthetic``: Gaussian stand-ins of the same size, no MetaWorld). Prints a table of ms per
step, samples per second (transitions per second, batch 128), the wall time of one paper-sized round
(20 epochs) for one client, and the extrapolated paper-sized pretraining (7 clients x 100 rounds x 20
epochs, plus the per-round summaries). The box is shared and noisy: every row is the median of
``--repeats`` runs, and the naive loop is the baseline measured in the same run; CPU time (process
time) is shown beside wall time because it is less sensitive to other processes.

``--options``: also the step of each F-DRL+ representation option (issue 28: output_norm, dynamics_target = ema,
dynamics_shapes_encoder, wrong_action_form = infonce, and all of them together) against the paper's step, each a
stack of ``--clients`` clients, interleaved in the same run; prints each one's cost ratio to the paper step.

Issue 15: the step's gradients were hand-derived (``fused.py``, a hand-written stacked backward) until
this run decided for autograd on the loss written once (``--synthetic --compiled --repeats 7``, one
thread, the rows interleaved in one process, load ~9-11 on this 2-core box; ms per step, median):

| step (7 clients, batch 128)         | wall ms/step | cpu ms/step |
|---|---|---|
| hand gradients, eager               | 17.30 | 6.41 |
| hand gradients, compiled (default)  | 12.03 | 4.73 |
| autograd (torch.func.grad), eager   | 32.29 | 12.57 |
| autograd, compiled                  | 12.62 | 5.06 |

compiled autograd / compiled hand: 1.049 wall, 1.070 CPU (within the 10% of the decision rule, so the hand
path was deleted). Eager, ``torch.autograd.grad`` instead of ``torch.func.grad`` (what eager runs now):
10.03 vs 6.35 CPU ms per step for the hand path (1.58x slower, a separate run of 5 interleaved repeats).
One client: hand compiled 1.01, autograd compiled 1.06 CPU ms per step. Rechecked with the final code
(StackedMLP layers, per-tensor masked Adam) against the hand path of 1b6d427 imported in the same process
(7 interleaved repeats, 7 clients, synthetic data, load ~12, CPU ms per step): hand eager 7.37, autograd eager
11.13 (1.51x); hand compiled 5.48, autograd compiled 5.86 (1.07x, wall 1.07x). With the weights held as
[N, in, out] in memory (66f3e6e), 5 repeats, load ~5.5: eager 5.25 vs 7.60 (1.45x), compiled 3.76 vs 3.95 (1.05x).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from fdrl.config import CollectSection, RepresentationSection
from fdrl.data import Transitions, collect_episodes, episodes_to_transitions, split_episodes
from fdrl.representation.local_training import ClientStack, epoch_plan

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the readable reference lives in the tests
from tests.representation_reference import build_networks, make_optimizer, train_modules_epoch  # noqa: E402

CLIENTS, ROUNDS, EPOCHS = 7, 100, 20


def dataset(synthetic: bool) -> tuple[Transitions, Transitions]:
    cfg = CollectSection()
    if synthetic:
        rng = np.random.default_rng(0)

        def fake(n: int) -> Transitions:
            obs = rng.normal(size=(n, 39)).astype(np.float32)
            actions = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
            return Transitions(obs, actions, rng.normal(size=n).astype(np.float32),
                               obs + 0.01 * rng.normal(size=(n, 39)).astype(np.float32), np.zeros(n, bool),
                               np.zeros(n, bool), np.zeros(n, np.int64), np.zeros(n, bool))
        return fake(8000), fake(2000)
    episodes = collect_episodes("drawer-open-v3", cfg, 0)
    splits = split_episodes(episodes, cfg.validation_fraction, 1)
    return episodes_to_transitions(episodes, splits["train"]), episodes_to_transitions(episodes, splits["validation"])


def timed(fn) -> tuple[float, float]:
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


def median_of(repeats: int, fn) -> tuple[float, float]:
    runs = [timed(fn) for _ in range(repeats)]
    return statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--synthetic", action="store_true")
    parser.add_argument("--compiled", action="store_true", help="also the compiled step (representation.compile)")
    parser.add_argument("--clients", type=int, default=CLIENTS, help="clients of the stacked rows")
    parser.add_argument("--options", action="store_true", help="also the F-DRL+ options' steps (issue 28)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = RepresentationSection()
    train, validation = dataset(args.synthetic)
    steps_per_epoch = len(train) // cfg.batch_size

    encoder, dynamics = build_networks(cfg)
    optimizer = make_optimizer(encoder, dynamics, cfg)
    rng = np.random.default_rng(0)
    plan = epoch_plan(len(train), cfg.batch_size, rng, cfg.pair_sampling)
    train_modules_epoch(encoder, dynamics, optimizer, train, plan, cfg)  # warm-up
    naive = median_of(args.repeats, lambda: train_modules_epoch(encoder, dynamics, optimizer, train, plan, cfg))

    clients = args.clients
    forms = [False, True] if args.compiled else [False]  # representation.compile = on: the step under torch.compile
    stacks = {(compiled, n): ClientStack.create(cfg, list(range(n)), compiled=compiled)
              for compiled in forms for n in (1, clients)}
    for (_, n), stack in stacks.items():
        stack.train_round([train] * n, 1, list(range(n)))  # warm-up (and the compile)
    runs = {key: [] for key in stacks}
    for _ in range(args.repeats):  # interleaved, so that a change of load hits every row alike
        for (compiled, n), stack in stacks.items():
            runs[compiled, n].append(timed(lambda s=stack, n=n: s.train_round([train] * n, 1, list(range(n)))))
    results = {key: (statistics.median(r[0] for r in rs), statistics.median(r[1] for r in rs))
               for key, rs in runs.items()}
    summaries = median_of(args.repeats, lambda: stacks[False, clients].summaries([validation] * clients,
                                                                                       list(range(clients))))
    paper_round = timed(lambda: stacks[False, 1].train_round([train], EPOCHS, [0]))

    def row(name: str, clients: int, epoch: tuple[float, float]) -> None:
        per_step = [t / steps_per_epoch * 1e3 for t in epoch]
        samples = clients * steps_per_epoch * cfg.batch_size / epoch[0]
        print(f"| {name:38s} | {clients:7d} | {per_step[0]:9.2f} | {per_step[1]:9.2f} | {samples:12,.0f} "
              f"| {naive[0] * clients / epoch[0]:8.2f} |")

    print(f"threads {args.threads}, {len(train)} training transitions, {steps_per_epoch} steps of {cfg.batch_size} "
          f"per epoch, median of {args.repeats}")
    print("| local training                         | clients | wall ms/step | cpu ms/step | samples/s "
          "| speed-up vs naive |")
    print("|---|---|---|---|---|---|")
    row("naive loop (nn.Module + torch Adam)", 1, naive)
    for (compiled, n), result in results.items():
        row(f"ClientStack{' compiled' if compiled else ''}, {n} client{'s' if n > 1 else ''}", n, result)
    total_stack = ROUNDS * (EPOCHS * results[False, clients][0] + summaries[0])
    total_naive = ROUNDS * EPOCHS * CLIENTS * naive[0]
    print()
    print(f"one paper-sized round ({EPOCHS} epochs) for one client, ClientStack: {paper_round[0]:.1f} s wall "
          f"({paper_round[1]:.1f} s cpu); naive loop: {EPOCHS * naive[0]:.1f} s (extrapolated)")
    if args.compiled:
        eager, compiled = results[False, clients], results[True, clients]
        print(f"compiled / eager step, {clients} clients: wall {compiled[0] / eager[0]:.3f}, "
              f"cpu {compiled[1] / eager[1]:.3f}")
    print(f"summaries of {CLIENTS} clients per round: {summaries[0] * 1e3:.0f} ms")
    print(f"paper-sized pretraining ({CLIENTS} clients x {ROUNDS} rounds x {EPOCHS} epochs), extrapolated: "
          f"ClientStack {total_stack / 60:.1f} min, naive per-client loop {total_naive / 60:.1f} min "
          f"(ratio {total_naive / total_stack:.2f})")
    if args.options:
        option_costs(cfg, train, args.clients, args.repeats, steps_per_epoch, forms)


OPTIONS = {
    "paper": {},
    "output_norm = avg_l1": {"output_norm": "avg_l1"},
    "output_norm = layer_norm": {"output_norm": "layer_norm"},
    "dynamics_target = ema": {"dynamics_target": "ema"},
    "dynamics_shapes_encoder": {"dynamics_shapes_encoder": True},
    "wrong_action_form = infonce (K 7)": {"wrong_action_form": "infonce", "wrong_action_count": 7},
    "all of them (avg_l1)": {"output_norm": "avg_l1", "dynamics_target": "ema", "dynamics_shapes_encoder": True,
                             "wrong_action_form": "infonce", "wrong_action_count": 7},
}


def option_costs(cfg: RepresentationSection, train: Transitions, clients: int, repeats: int, steps: int,
                 forms: list[bool]) -> None:
    """ms per step of each option's stack against the paper's, rows interleaved in one run."""
    stacks = {(name, compiled): ClientStack.create(dataclasses.replace(cfg, **change), list(range(clients)),
                                                   compiled=compiled)
              for name, change in OPTIONS.items() for compiled in forms}
    for stack in stacks.values():
        stack.train_round([train] * clients, 1, list(range(clients)))  # warm-up (and the compile)
    runs = {key: [] for key in stacks}
    for _ in range(repeats):
        for key, stack in stacks.items():
            runs[key].append(timed(lambda s=stack: s.train_round([train] * clients, 1, list(range(clients)))))
    print()
    print(f"F-DRL+ options, {clients} clients, median of {repeats} interleaved epochs")
    print("| step | compiled | wall ms/step | cpu ms/step | wall / paper | cpu / paper |")
    print("|---|---|---|---|---|---|")
    for (name, compiled), rs in runs.items():
        wall, cpu = (statistics.median(r[i] for r in rs) for i in (0, 1))
        base = runs["paper", compiled]
        base_wall, base_cpu = (statistics.median(r[i] for r in base) for i in (0, 1))
        print(f"| {name} | {'yes' if compiled else 'no'} | {wall / steps * 1e3:.2f} | {cpu / steps * 1e3:.2f} "
              f"| {wall / base_wall:.3f} | {cpu / base_cpu:.3f} |")


if __name__ == "__main__":
    main()
