"""Read what the stages wrote into a run directory: RL learning curves and pretraining round logs.

Everything here tolerates a partial run (a stage still going, a method not run yet): missing files give
empty results, never errors; corrupt files are one-line ``DataError``s naming the file.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fdrl.errors import DataError
from fdrl.io import read_csv, read_json
from fdrl.layout import RunLayout

RESULT_COLUMNS = ("method", "task", "seed", "step", "success", "return")


@dataclass(frozen=True)
class Curves:
    """Learning curves of one (method, task): ``success``/``returns`` [seeds, checkpoints] at ``steps``."""

    method: str
    task: str
    seeds: list[int]
    steps: np.ndarray
    success: np.ndarray
    returns: np.ndarray


def read_results_csv(path: Path) -> list[dict]:
    """Rows of one ``results.csv`` (method, task, seed, step, success, return) with typed values."""
    try:
        rows = read_csv(path, RESULT_COLUMNS, "; delete it and rerun `fdrl train`")
        return [{"method": r["method"], "task": r["task"], "seed": int(r["seed"]), "step": int(r["step"]),
                 "success": float(r["success"]), "return": float(r["return"])} for r in rows]
    except (ValueError, TypeError, KeyError) as exc:
        raise DataError(f"{path} has a malformed row ({exc}); delete it and rerun `fdrl train`") from None


def load_curves(layout: RunLayout, methods: list[str], tasks: list[str]) -> dict[tuple[str, str], Curves]:
    """Every (method, task) with at least one evaluated seed. Seeds are aligned on the checkpoints all of
    them have reached (a seed still training shortens the curve rather than leaving holes)."""
    out = {}
    for method in methods:
        for task in tasks:
            per_seed = {}
            for path in sorted((layout.root / "rl" / method / task).glob("seed*/results.csv")):
                rows = read_results_csv(path)
                if rows:
                    per_seed[rows[0]["seed"]] = {r["step"]: (r["success"], r["return"]) for r in rows}
            if not per_seed:
                continue
            common = sorted(set.intersection(*(set(d) for d in per_seed.values())))
            if not common:
                continue
            seeds = sorted(per_seed)
            values = np.array([[per_seed[s][step] for step in common] for s in seeds], dtype=np.float64)
            out[(method, task)] = Curves(method, task, seeds, np.array(common), values[..., 0], values[..., 1])
    return out


DIAGNOSTICS = ("val_mse_ratio", "val_wrong_action_accuracy", "val_dynamics", "val_trivial_dynamics", "val_z_std")
"""Held-out F_phi diagnostics per client in the round logs and ``final_fit.json``: eq 6 of F_phi over that of
the trivial predictor z(s') ~ z(s) (< 1: F_phi predicts better), the fraction of pairs where the true action's
prediction is closer (cosine) to z(s') than a permuted one's (eq 7; 0.5 = chance; a tie counts as a miss, and
float32 cosines of latents far from the origin tie often: `fdrl diagnose` counts the ties), both MSEs, and z's std."""


@dataclass
class Rounds:
    """The server's per-round log of one pretraining seed of one method (section 4.5): one file per round."""

    method: str
    seed: int = 0
    rounds: list[int] = field(default_factory=list)
    clients: list[str] = field(default_factory=list)
    weights: np.ndarray | None = None
    """[rounds, clients] aggregation weights w_i^(r)."""
    similarity: np.ndarray | None = None
    """[rounds, clients] similarity scores sim_i (eq 11), when logged."""
    losses: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    """client -> loss term -> [rounds] (the mean over the round's local epochs; NaN where the client's reply
    was excluded from a round)."""
    diagnostics: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    """client -> diagnostic (``DIAGNOSTICS``) -> [rounds]; NaN where a round did not log it."""


def _round_losses(entry: object) -> dict[str, float]:
    """One client's loss terms in one round: the mean over its per-epoch dicts (or a single dict)."""
    epochs = entry if isinstance(entry, list) else [entry]
    terms: dict[str, list[float]] = {}
    for epoch in epochs:
        if isinstance(epoch, dict):
            for key, value in epoch.items():
                if isinstance(value, (int, float)) and not isinstance(value, bool):
                    terms.setdefault(key, []).append(float(value))
    return {k: float(np.mean(v)) for k, v in terms.items()}


def _redo_pretraining(layout: RunLayout, method: str) -> str:
    """The fix for a damaged round log: round logs cannot be rebuilt from the final state, only rerun."""
    return (f"round logs cannot be rebuilt, so delete {layout.pretrain_method(method)} and "
            f"{layout.stage_marker(f'pretrain-{method}')}, then rerun `fdrl pretrain --method {method}`")


def _read_round(layout: RunLayout, method: str, path: Path) -> dict:
    try:
        log = read_json(path)
    except DataError:
        log = None
    if not isinstance(log, dict):
        raise DataError(f"round log {path} is corrupt; {_redo_pretraining(layout, method)}") from None
    return log


def _numbers(entry: object) -> dict[str, float]:
    """The numeric values of a dict (anything else: none)."""
    if not isinstance(entry, dict):
        return {}
    return {k: float(v) for k, v in entry.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}


def load_rounds(layout: RunLayout, method: str, seed: int = 0) -> Rounds:
    """Stack ``rounds/round_XXXX.json`` of pretraining seed ``seed`` of ``method`` into arrays; an empty
    ``Rounds`` if none exist yet."""
    paths = sorted(layout.rounds(method, seed).glob("round_*.json"))
    result = Rounds(method, seed)
    logs = [_read_round(layout, method, p) for p in paths]
    if not logs:
        return result
    clients = list(logs[0].get("clients") or [])
    weights, similarity = [], []
    for path, log in zip(paths, logs, strict=True):
        if list(log.get("clients") or []) != clients:
            raise DataError(f"{path} lists other clients than {paths[0].name}; {_redo_pretraining(layout, method)}")
        result.rounds.append(int(log.get("round", len(result.rounds) + 1)))
        if log.get("weights") is not None:
            weights.append(np.asarray(log["weights"], dtype=np.float64))
        if log.get("similarity") is not None:
            similarity.append(np.array(log["similarity"], dtype=np.float64))  # None (excluded) -> NaN
        k = len(result.rounds) - 1
        for client, entry in (log.get("losses") or {}).items():
            for term, value in _round_losses(entry).items():
                result.losses.setdefault(client, {}).setdefault(term, {})[k] = value
        for client, entry in (log.get("diagnostics") or {}).items():
            for key, value in _numbers(entry).items():
                result.diagnostics.setdefault(client, {}).setdefault(key, {})[k] = value
    result.clients = clients
    n = len(result.rounds)
    if len(weights) == n and clients and all(w.shape == (len(clients),) for w in weights):
        result.weights = np.stack(weights)
    if len(similarity) == n and clients and all(s.shape == (len(clients),) for s in similarity):
        result.similarity = np.stack(similarity)
    result.losses = _by_round(result.losses, n)
    result.diagnostics = _by_round(result.diagnostics, n)
    return result


def _by_round(values: dict[str, dict[str, dict[int, float]]], n: int) -> dict[str, dict[str, np.ndarray]]:
    """client -> key -> {round index: value} as client -> key -> [n] (NaN where missing)."""
    return {c: {t: np.array([v.get(k, np.nan) for k in range(n)]) for t, v in terms.items()}
            for c, terms in values.items()}


@dataclass(frozen=True)
class FinalFit:
    """``final_fit.json`` of one pretraining seed: held-out diagnostics per client before/after the F_phi fit."""

    method: str
    seed: int
    epochs: int
    before: dict[str, dict[str, float]]
    """client -> diagnostic -> value before the fit."""
    after: dict[str, dict[str, float]]


def load_final_fit(layout: RunLayout, method: str, seed: int = 0) -> FinalFit | None:
    """The final F_phi fit's record of ``method``'s pretraining seed ``seed``; None when it does not exist."""
    path = layout.final_fit(method, seed)
    if not path.is_file():
        return None
    data = read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("clients"), dict):
        raise DataError(f"{path} is not a final-fit record ({{\"epochs\", \"clients\"}}); "
                        f"{_redo_pretraining(layout, method)}")
    clients = data["clients"]
    return FinalFit(method, seed, int(data.get("epochs", 0)),
                    {c: _numbers(v.get("before")) for c, v in clients.items() if isinstance(v, dict)},
                    {c: _numbers(v.get("after")) for c, v in clients.items() if isinstance(v, dict)})
