"""How large are the frozen embeddings TD3 reads, and does eq 7 still see the action? (issue 13, Centralized)

Reads a study's committed encoder files (``results/table2/pretrain/<method>/seed<k>/encoders/<task>.safetensors``)
and the clients' collected datasets (``fdrl collect --preset table2`` writes them; the study's are collected with
``run.seed`` 0, so any table2 run directory's ``data/`` holds the same rows), and prints, on each task's
validation split and for every (method, seed):

- the scale of TD3's extra inputs against the state's: ||s||, ||z(s)||, the mean per-dimension std of z(s) on the
  task's states, and the per-step move ||z(s') - z(s)||;
- what that does to eq 7's cosines: mean 1 - cos(z_hat(s, a), z(s')) and the fraction of rows where
  cos(z_hat(s, a), z(s')) == cos(z_hat(s, a~), z(s')) in float32 (a~ a derangement, as the diagnostics draw it);
  the diagnostics' wrong-action accuracy counts those ties as misses, so the table gives it beside the accuracy
  over the untied rows;
- for the pooled Centralized client: z(s)'s std over all seven tasks' states against within one task;
- with ``--refit K``: the final F_phi fit (``representation.final_dynamics_epochs`` epochs, as pretraining runs it)
  repeated K times from Centralized seed 0's exported pair on the pooled split, each with another minibatch draw:
  the spread of its held-out MSE ratio is the fit's own noise at this latent scale (~1 min per draw).

    python benchmarks/embedding_scale.py --data runs/table2/data --pretrain results/table2/pretrain
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from fdrl.config import RepresentationSection
from fdrl.data import ClientData, Transitions, load_client_data
from fdrl.evaluation.tables import markdown_table
from fdrl.federation.client import pooled_data
from fdrl.representation.dynamics import cosine

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the module-level reference lives in the tests
from fdrl.representation.local_training import derangement  # noqa: E402
from tests.representation_reference import fit_modules, load_modules, module_diagnostics  # noqa: E402

METHODS = ("centralized", "fedavg", "fdrl")


def _tensor(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float32)


@torch.no_grad()
def scale_row(path: Path, split: Transitions, seed: int) -> list[str]:
    """One encoder file's row on ``split`` (the columns of ``HEADER``)."""
    encoder, dynamics = load_modules(path)
    s, s_next, a = _tensor(split.observations), _tensor(split.next_observations), _tensor(split.actions)
    z, z_next = encoder(s), encoder(s_next)
    wrong = a[torch.as_tensor(derangement(len(a), np.random.default_rng(seed)))]
    z_hat, z_hat_wrong = dynamics(z, a), dynamics(z, wrong)
    right, other = cosine(z_hat, z_next), cosine(z_hat_wrong, z_next)
    tie = right == other
    untied = (right[~tie] > other[~tie]).float().mean() if bool((~tie).any()) else torch.tensor(float("nan"))
    return [f"{z.norm(dim=-1).mean():.0f}", f"{z.std(0).mean():.2f}", f"{(z_next - z).norm(dim=-1).mean():.3f}",
            f"{(1 - right).mean():.1e}", f"{tie.float().mean():.2f}", f"{(right > other).float().mean():.2f}",
            f"{untied:.2f}"]


HEADER = ["method", "seed", "‖z(s)‖", "z(s) std (task)", "‖z(s') − z(s)‖", "1 − cos(ẑ, z(s'))", "eq 7 ties",
          "wrong-action acc. (ties = miss)", "acc. untied"]


@torch.no_grad()
def pooled_rows(pretrain: Path, splits: dict[str, Transitions]) -> list[list[str]]:
    """Centralized's one encoder per seed: z(s) std over every task's states against the mean within one task."""
    rows = []
    task = next(iter(splits))  # the pooled encoder is published to every task's encoder path: any one will do
    for path in sorted(pretrain.glob(f"centralized/seed*/encoders/{task}.safetensors")):
        encoder, _ = load_modules(path)
        zs = [encoder(_tensor(split.observations)) for split in splits.values()]
        pooled, within = torch.cat(zs).std(0).mean(), torch.stack([z.std(0).mean() for z in zs]).mean()
        rows.append([path.parts[-3], f"{pooled:.1f}", f"{within:.1f}"])
    return rows


def refit_rows(path: Path, data: list[ClientData], draws: int) -> list[list[str]]:
    """The final fit repeated ``draws`` times from the pair in ``path`` on the pooled splits of ``data``."""
    pooled, cfg = pooled_data(data), RepresentationSection()
    encoder, exported = load_modules(path)
    ratio = module_diagnostics(encoder, exported, pooled.validation, np.random.default_rng(0))["val_mse_ratio"]
    rows = [["as exported", f"{ratio:.2f}"]]
    for draw in range(draws):
        _, dynamics = load_modules(path)
        fit_modules(encoder, dynamics, pooled.train, cfg, cfg.final_dynamics_epochs, np.random.default_rng(100 + draw))
        after = module_diagnostics(encoder, dynamics, pooled.validation, np.random.default_rng(0))
        rows.append([f"refit, draw {draw}", f"{after['val_mse_ratio']:.2f}"])
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True, help="a run's data/ directory (fdrl collect's output)")
    parser.add_argument("--pretrain", type=Path, default=Path("results/table2/pretrain"))
    parser.add_argument("--tasks", default="window-open-v3,drawer-open-v3", help="comma list of downstream tasks")
    parser.add_argument("--seed", type=int, default=0, help="seed of the wrong-action derangement")
    parser.add_argument("--refit", type=int, default=0, metavar="K", help="repeat Centralized's final fit K times")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    found = args.data.iterdir() if args.data.is_dir() else []
    clients = sorted(p.name for p in found if (p / "manifest.json").is_file())
    if not clients:
        sys.exit(f"{args.data} holds no collected datasets: run `fdrl collect --preset table2 --out DIR` and pass "
                 f"DIR/data")
    data = [load_client_data(args.data / t, t) for t in clients]
    splits = {part.task: part.validation for part in data}
    for task in args.tasks.split(","):
        if task not in splits:
            sys.exit(f"{args.data} has no dataset of {task}: collect it (fdrl collect) or drop it from --tasks")
        split = splits[task]
        paths = [(m, p) for m in METHODS for p in sorted(args.pretrain.glob(f"{m}/seed*/encoders/{task}.safetensors"))]
        rows = [[method, path.parts[-3], *scale_row(path, split, args.seed)] for method, path in paths]
        print(f"## {task}: {len(split)} validation rows, ‖s‖ = {_tensor(split.observations).norm(dim=-1).mean():.2f}\n")
        print(markdown_table((HEADER, rows)))
    print(f"## Centralized: z(s) std over all {len(splits)} tasks' validation states against within one task\n")
    print(markdown_table((["seed", "pooled std", "mean within-task std"], pooled_rows(args.pretrain, splits))))
    if args.refit:
        path = args.pretrain / "centralized" / "seed0" / "encoders" / f"{clients[0]}.safetensors"
        print(f"## Centralized seed 0: the final fit from the exported pair, {args.refit} draws (pooled validation)\n")
        print(markdown_table((["pair", "MSE ratio vs z(s') ~ z(s)"], refit_rows(path, data, args.refit))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
