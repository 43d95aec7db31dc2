"""How selective and how stable the aggregation weights of pretraining runs are (issue: weights at paper scale).

For each run directory (and method, pretraining seed): per round the effective number of clients 1/sum(w^2),
the spread of the similarity scores (eq 11), the weight range; from round to round the L1 change of the
weight vector and the Spearman rank correlation of consecutive weight vectors (1 = the same order). With
``--temperatures`` it also recomputes, from each round's logged scores, the weights other settings would have
given (offline: the training those weights would have caused is not rerun).

    python docs/experiments/scripts/aggregation_weights.py runs/measure/w-none runs/measure/w-z1 --from-round 5 \\
        --temperatures none:0.01,zscore:0.5,zscore:1,zscore:2
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from fdrl.federation.aggregation import effective_clients, mix_with_uniform, softmax, standardise_scores
from fdrl.io import read_json


def load(run: Path, method: str, seed: int) -> list[dict]:
    paths = sorted((run / "pretrain" / method / f"seed{seed}" / "rounds").glob("round_*.json"))
    if not paths:
        raise SystemExit(f"{run}: no round logs of {method} seed {seed}")
    return [read_json(p) for p in paths]


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1]) if ra.std() > 0 and rb.std() > 0 else float("nan")


def summarise(weights: np.ndarray) -> dict[str, float]:
    eff = np.array([effective_clients(w) for w in weights])
    change = np.abs(np.diff(weights, axis=0)).sum(axis=1)
    ranks = [spearman(a, b) for a, b in zip(weights[:-1], weights[1:], strict=True)]
    top = np.argmax(weights, axis=1)
    return {"eff_min": eff.min(), "eff_median": float(np.median(eff)), "eff_max": eff.max(),
            "w_min": weights.min(), "w_max": weights.max(), "l1_change_median": float(np.median(change)),
            "rank_corr_median": float(np.nanmedian(ranks)),
            "top_client_share": float(np.bincount(top).max() / len(top))}


def offline_weights(logs: list[dict], normalisation: str, temperature: float, uniform_mix: float) -> np.ndarray:
    out = []
    for log in logs:
        scores = np.array([s for s in log["similarity"] if s is not None])
        if normalisation == "zscore":
            scores = standardise_scores(scores)
        out.append(mix_with_uniform(softmax(scores, temperature), uniform_mix))
    return np.array(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", type=Path, nargs="+")
    parser.add_argument("--method", default="fdrl")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--from-round", type=int, default=1, help="first round in the summary")
    parser.add_argument("--uniform-mix", type=float, default=0.5, help="eq 12's alpha for the offline rows")
    parser.add_argument("--temperatures", default="", help="NORMALISATION:T,... recomputed offline")
    parser.add_argument("--per-round", action="store_true", help="also print effective clients per round")
    args = parser.parse_args(argv)
    header = ("| run | weights | rounds | eff. clients min / median / max | weight min / max | spread median | "
              "L1 change median | rank corr. median | top client's share of rounds |")
    print(header)
    print("|---|---|---|---|---|---|---|---|---|")
    for run in args.runs:
        logs = [log for log in load(run, args.method, args.seed) if log["round"] >= args.from_round]
        spread = float(np.median([log["similarity_spread"] for log in logs]))
        rows = [("logged", np.array([log["weights"] for log in logs]))]
        for item in filter(None, args.temperatures.split(",")):
            normalisation, temperature = item.split(":")
            rows.append((f"offline {normalisation} T={temperature}",
                         offline_weights(logs, normalisation, float(temperature), args.uniform_mix)))
        for label, weights in rows:
            s = summarise(weights)
            print(f"| {run.name} | {label} | {logs[0]['round']}-{logs[-1]['round']} | {s['eff_min']:.2f} / "
                  f"{s['eff_median']:.2f} / {s['eff_max']:.2f} | {s['w_min']:.3f} / {s['w_max']:.3f} | {spread:.4f} | "
                  f"{s['l1_change_median']:.3f} | {s['rank_corr_median']:.2f} | {s['top_client_share']:.2f} |")
        if args.per_round:
            eff = [f"{log['round']}:{log['effective_clients']:.2f}" for log in logs]
            print(f"\n{run.name} effective clients per round: " + " ".join(eff) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
