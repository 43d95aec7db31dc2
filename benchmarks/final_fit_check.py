"""The final F_phi fit (``representation.final_dynamics_epochs``) measured on a finished pretraining.

For every client of a run's method and pretraining seed it rebuilds the exported pair (eq 14 with the
final global encoder, the client's local F_phi from ``state.npz``) and reports held-out numbers on the
client's validation split: F_phi's MSE against the trivial predictor z(s') ~ z(s) (ratio < 1: F_phi beats
it) and the wrong-action accuracy, for

- the pair as exported without a fit (0 epochs: the paper's procedure),
- the local F_phi fitted E epochs on the frozen encoder (warm start), for each E of ``--epochs``,
- a fresh F_phi of each form fitted E epochs (``--forms``; residual with ``--residual-wrong-action`` as w_wa).

    python benchmarks/final_fit_check.py runs/measure/w-z1 --epochs 5,20,50 --forms paper,residual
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

from fdrl.federation.aggregation import interpolate
from fdrl.federation.client import create_stack
from fdrl.federation.methods import client_ids, load_client
from fdrl.federation.records import load_state
from fdrl.layout import open_run_dir
from fdrl.representation.final_fit import fit_dynamics
from fdrl.representation.local_training import validation_diagnostics
from fdrl.representation.networks import build_networks


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path)
    parser.add_argument("--method", default="fdrl")
    parser.add_argument("--seed", type=int, default=0, help="pretraining seed")
    parser.add_argument("--epochs", default="5,20,50")
    parser.add_argument("--forms", default="paper,residual", help="fresh F_phi forms to fit as well")
    parser.add_argument("--residual-wrong-action", type=float, default=0.1, help="w_wa of the residual form")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    config, layout = open_run_dir(args.run)
    state = load_state(layout, args.method, args.seed)
    if state is None or state.round < config.federation.rounds:
        raise SystemExit(f"{args.run}: {args.method} seed {args.seed} has not finished its rounds")
    epochs = [int(e) for e in args.epochs.split(",")]
    rows: dict[str, list[tuple[float, float]]] = {}
    seconds: dict[str, list[float]] = {}

    def record(label: str, encoder, dynamics, validation, seed: int) -> None:
        d = validation_diagnostics(encoder, dynamics, validation, np.random.default_rng(seed))
        rows.setdefault(label, []).append((d["val_mse_ratio"], d["val_wrong_action_accuracy"]))

    clients = client_ids(config, args.method)
    for c, client in enumerate(clients):
        data = load_client(config, layout, args.method, client)
        stack = create_stack(config, [args.seed], "cpu")
        stack.load_state_arrays(0, state.clients[client])
        local = {k: v for k, v in stack.get_params(0).items()}
        stack.set_params(0, interpolate(state.global_params, local, config.federation.global_mix))
        encoder, exported = stack.modules(0)
        record("exported pair, no fit (paper)", encoder, exported, data.validation, c)
        for e in epochs:
            _, dynamics = stack.modules(0)
            start = time.perf_counter()
            fit_dynamics(encoder, dynamics, data.train, config.representation, e, np.random.default_rng(100 + c))
            seconds.setdefault(f"warm {e}", []).append(time.perf_counter() - start)
            record(f"local F_phi + fit {e} epochs", encoder, dynamics, data.validation, c)
        for form in filter(None, args.forms.split(",")):
            cfg = dataclasses.replace(config.representation, dynamics_form=form)
            if form == "residual":
                cfg = dataclasses.replace(cfg, weight_wrong_action=args.residual_wrong_action)
            for e in epochs:
                torch.manual_seed(1000 + c)
                _, dynamics = build_networks(cfg)
                fit_dynamics(encoder, dynamics, data.train, cfg, e, np.random.default_rng(100 + c))
                record(f"fresh {form} F_phi (w_wa {cfg.weight_wrong_action:g}) + fit {e} epochs", encoder,
                       dynamics, data.validation, c)
    print(f"{args.run} {args.method} seed {args.seed}: held-out F_phi / trivial z(s') ~ z(s) MSE ratio and "
          f"wrong-action accuracy per client ({', '.join(clients)})")
    print("| F_phi | MSE ratio per client | median ratio | wrong-action acc. per client | median acc. |")
    print("|---|---|---|---|---|")
    for label, values in rows.items():
        ratios, accs = [v[0] for v in values], [v[1] for v in values]
        print(f"| {label} | {' '.join(f'{r:.3g}' for r in ratios)} | {statistics.median(ratios):.3g} | "
              f"{' '.join(f'{a:.2f}' for a in accs)} | {statistics.median(accs):.2f} |")
    for label, values in seconds.items():
        print(f"fit time, {label} epochs: {statistics.median(values):.2f} s per client (median)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
