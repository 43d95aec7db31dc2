"""Eq 7 as written against its displacement form (``representation.wrong_action_cosine``), on a study's encoders.

For every (method, pretraining seed, task) asked for, it takes the committed exported pair
(``<pretrain>/<method>/seed<k>/encoders/<task>.safetensors``) and the task's collected dataset, goes on fitting
that F_phi on the frozen E_theta for E epochs of eq 8 with each choice of ``wrong_action_cosine`` (the same
minibatches for both), and prints, on the task's validation split, for the exported pair and each fit:

- the held-out MSE of z_hat(s, a) against the trivial predictor z(s') ~ z(s) (ratio < 1: F_phi beats it);
- eq 7 in each form (ln 2 = 0.693 is a margin of 0: no preference for the true action);
- the wrong-action accuracy in each form: the fraction of rows where the true action's cosine beats a
  derangement's (absolute: of z_hat and z(s'); displacement: of z_hat - z(s) and z(s') - z(s)); rows whose two
  cosines are equal in float32 count as misses, as in the pretraining diagnostics.

The question it answers: once eq 7's absolute cosines sit at 1 (docs/experiments/embedding-scale-2026-12-21.md),
does eq 7 on the displacements make z(s, a) carry the action, and at what cost in eq 6?
A fresh F_phi would be no test: at the study's latent scale its eq 6 starts near 1e5 and outweighs eq 7 (at most
a few units) for many epochs; the exported F_phi has already fitted eq 6.

    python benchmarks/wrong_action_cosine.py --data runs/table2/data --pretrain results/table2/pretrain \
        --methods fdrl --seeds 0 --tasks window-open-v3,drawer-open-v3 --epochs 20
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from fdrl.config import RepresentationSection
from fdrl.data import Transitions, load_client_data
from fdrl.evaluation.tables import markdown_table
from fdrl.representation.dynamics import wrong_action_loss, wrong_action_margin
from fdrl.representation.local_training import derangement

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the module-level reference lives in the tests
from tests.representation_reference import fit_modules, load_modules  # noqa: E402

CHOICES = ("absolute", "displacement")
HEADER = ["method", "seed", "task", "F_phi fitted with eq 7", "MSE ratio", "eq 7 absolute", "eq 7 displacement",
          "accuracy absolute", "accuracy displacement", "fit s"]


def _tensor(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float32)


@torch.no_grad()
def held_out(encoder, dynamics, split: Transitions, cfg: RepresentationSection, seed: int) -> list[str]:
    """MSE ratio, eq 7 in both forms, accuracy in both forms on ``split`` (columns after the fit's)."""
    s, s_next, a = _tensor(split.observations), _tensor(split.next_observations), _tensor(split.actions)
    z, z_next = encoder(s), encoder(s_next)
    wrong = a[torch.as_tensor(derangement(len(a), np.random.default_rng(seed)))]
    z_hat, z_hat_wrong = dynamics(z, a), dynamics(z, wrong)
    ratio = (z_hat - z_next).square().sum(-1).mean() / (z - z_next).square().sum(-1).mean()
    losses = [wrong_action_loss(z_hat, z_hat_wrong, z_next, cfg.contrastive_temperature, cfg.contrastive_eps, origin)
              for origin in (None, z)]
    accuracies = [(wrong_action_margin(z_hat, z_hat_wrong, z_next, origin) > 0).float().mean() for origin in (None, z)]
    return [f"{ratio:.3g}", *(f"{x:.4f}" for x in losses), *(f"{x:.2f}" for x in accuracies)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True, help="a table2 run's data/ (fdrl collect)")
    parser.add_argument("--pretrain", type=Path, required=True, help="results/table2/pretrain or a run's")
    parser.add_argument("--methods", default="fdrl")
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--tasks", default="window-open-v3,drawer-open-v3")
    parser.add_argument("--epochs", type=int, default=20, help="as representation.final_dynamics_epochs")
    parser.add_argument("--weight-wrong-action", type=float, default=RepresentationSection.weight_wrong_action,
                        help="w_wa of eq 8 in the fits")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    base = RepresentationSection(weight_wrong_action=args.weight_wrong_action)
    datasets = {task: load_client_data(args.data / task, task) for task in args.tasks.split(",")}
    rows = []
    for method in args.methods.split(","):
        for seed in (int(k) for k in args.seeds.split(",")):
            for task, data in datasets.items():
                path = args.pretrain / method / f"seed{seed}" / "encoders" / f"{task}.safetensors"
                encoder, exported = load_modules(path)
                rows.append([method, str(seed), task, "(exported, no fit)",
                             *held_out(encoder, exported, data.validation, base, seed), "0"])
                for choice in CHOICES:
                    cfg = dataclasses.replace(base, wrong_action_cosine=choice)
                    dynamics = copy.deepcopy(exported)
                    start = time.perf_counter()
                    fit_modules(encoder, dynamics, data.train, cfg, args.epochs, np.random.default_rng(100 + seed))
                    seconds = time.perf_counter() - start
                    rows.append([method, str(seed), task, choice, *held_out(encoder, dynamics, data.validation, cfg,
                                                                            seed), f"{seconds:.0f}"])
    print(f"exported F_phi fitted {args.epochs} more epochs of eq 8 on its frozen encoder (T = "
          f"{base.contrastive_temperature:g}, w_wa = {base.weight_wrong_action:g}); held-out split; "
          f"eq 7 at no preference = ln 2 = {math.log(2):.4f}")
    print(markdown_table((HEADER, rows)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
