"""Table 2 analogue (every task) and the across-task aggregate, as rows, CSV and Markdown."""

from __future__ import annotations

import csv
import io
import math

import numpy as np

from fdrl.config import ReportSection
from fdrl.evaluation.metrics import aggregate_across_tasks, relative_change, saturated, stability
from fdrl.evaluation.results import Curves

METHOD_LABELS = {"fdrl": "F-DRL (ours)", "fedavg": "FedAvg", "centralized": "Centralized", "local": "Local",
                 "raw": "Raw states"}

TABLE2_COLUMNS = ("task", "method", "seeds", "checkpoints", "window", "final_success", "mean_seed_std",
                  "auc_of_std", "std_of_auc", "d_mean_seed_std_vs_fedavg", "d_auc_of_std_vs_fedavg",
                  "d_std_of_auc_vs_fedavg", "saturated", "no_success")


def label(method: str) -> str:
    return METHOD_LABELS.get(method, method)


def stability_table(curves: dict[tuple[str, str], Curves], methods: list[str], tasks: list[str],
                    cfg: ReportSection) -> list[dict]:
    """One row per (task, method) with Table 2's metrics; ``fdrl`` rows carry the relative change (%) of each
    std metric against ``fedavg`` on the same task (negative = more stable); ``saturated`` flags tasks where
    every method reached ``cfg.saturation_threshold`` early (section 4.4 omits those from Table 2), ``no_success``
    tasks where no method succeeded at any checkpoint (their stds are 0 and say nothing either)."""
    rows = []
    for task in tasks:
        present = [m for m in methods if (m, task) in curves]
        is_saturated = saturated({m: curves[(m, task)].success for m in present}, cfg.saturation_threshold)
        no_success = all(not np.any(curves[(m, task)].success > 0) for m in present)
        metrics = {m: stability(curves[(m, task)].success, cfg.stability_window, cfg.std_ddof) for m in present}
        for m in present:
            s, c = metrics[m], curves[(m, task)]
            row = {"task": task, "method": m, "seeds": len(c.seeds), "checkpoints": int(c.steps.size),
                   "window": s.window_checkpoints, "final_success": s.final_success,
                   "mean_seed_std": s.mean_seed_std, "auc_of_std": s.auc_of_std, "std_of_auc": s.std_of_auc,
                   "saturated": is_saturated, "no_success": no_success}
            ref = metrics.get("fedavg") if m == "fdrl" else None
            for key in ("mean_seed_std", "auc_of_std", "std_of_auc"):
                row[f"d_{key}_vs_fedavg"] = relative_change(getattr(s, key), getattr(ref, key)) if ref else math.nan
            rows.append(row)
    return rows


def aggregate_table(curves: dict[tuple[str, str], Curves], methods: list[str], tasks: list[str],
                    reps: int, seed: int) -> list[dict]:
    """Per method, IQM and mean of final success across tasks with stratified-bootstrap 95% CIs (rliable).
    Only tasks that every listed method has results for enter, with the seeds all of them share."""
    present = [m for m in methods if any((m, t) in curves for t in tasks)]
    common = [t for t in tasks if all((m, t) in curves for m in present)]
    if not present or not common:
        return []
    runs = min(curves[(m, t)].success.shape[0] for m in present for t in common)
    scores = {m: np.stack([curves[(m, t)].success[:runs, -1] for t in common], axis=1) for m in present}
    aggregates = aggregate_across_tasks(scores, reps=reps, seed=seed)
    return [{"method": m, "tasks": a.tasks, "runs": a.runs, "iqm": a.iqm, "iqm_low": a.iqm_low,
             "iqm_high": a.iqm_high, "mean": a.mean, "mean_low": a.mean_low, "mean_high": a.mean_high}
            for m, a in aggregates.items()]


def to_csv(rows: list[dict], columns: tuple[str, ...] | None = None) -> str:
    columns = columns or (tuple(rows[0]) if rows else ())
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(columns), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: _plain(row.get(k)) for k in columns})
    return buffer.getvalue()


def _plain(value: object) -> object:
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    return value


def _num(value: float, digits: int = 2, signed: bool = False) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    return f"{value:+.{digits}f}" if signed else f"{value:.{digits}f}"


Cells = tuple[list[str], list[list[str]]]
"""A rendered table: header and body rows of strings (``markdown_table`` / the HTML report render it)."""


def stability_cells(rows: list[dict]) -> Cells:
    """Table 2 analogue: one block per task, fdrl's relative change vs FedAvg in parentheses."""
    header = ["Task", "Method", "Seeds", "Final success (%)", "Mean seed std ↓", "AUC of std ↓", "Std of AUC ↓"]
    body, previous = [], None
    for r in rows:
        flag = " (saturated)" if r["saturated"] else " (no success)" if r["no_success"] else ""
        task = r["task"] + flag if r["task"] != previous else ""
        previous = r["task"]
        cells = [_num(r[k]) + _delta(r.get(f"d_{k}_vs_fedavg")) if r["seeds"] > 1 else "n/a (1 seed)"
                 for k in ("mean_seed_std", "auc_of_std", "std_of_auc")]
        body.append([task, label(r["method"]), str(r["seeds"]), _num(r["final_success"]), *cells])
    return header, body


def _delta(value: float | None) -> str:
    if value is None or math.isnan(value):
        return ""
    return f" ({_num(value, 0, signed=True)}% vs FedAvg)"


def aggregate_cells(rows: list[dict]) -> Cells:
    header = ["Method", "Tasks", "Runs per task", "IQM final success (%) [95% CI]", "Mean final success (%) [95% CI]"]
    body = [[label(r["method"]), str(r["tasks"]), str(r["runs"]),
             f"{_num(r['iqm'], 1)} [{_num(r['iqm_low'], 1)}, {_num(r['iqm_high'], 1)}]",
             f"{_num(r['mean'], 1)} [{_num(r['mean_low'], 1)}, {_num(r['mean_high'], 1)}]"] for r in rows]
    return header, body


def markdown_table(cells: Cells) -> str:
    header, body = cells
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in body]
    return "\n".join(lines) + "\n"


def weights_table(rounds: list) -> list[dict]:
    """Per pretraining method: how selective the aggregation was (section 4.5), from its round logs."""
    from fdrl.evaluation.metrics import effective_clients, similarity_spread

    rows = []
    for r in rounds:
        if r.weights is None:
            continue
        n_eff = effective_clients(r.weights)
        normalised = r.weights / r.weights.sum(axis=1, keepdims=True)
        spread = similarity_spread(r.similarity) if r.similarity is not None else None
        rows.append({"method": r.method, "rounds": len(r.rounds), "clients": len(r.clients),
                     "mean_effective_clients": float(n_eff.mean()), "min_effective_clients": float(n_eff.min()),
                     "max_weight": float(normalised.max()), "min_weight": float(normalised.min()),
                     "mean_similarity_spread": float(spread.mean()) if spread is not None else math.nan})
    return rows


def weights_cells(rows: list[dict]) -> Cells:
    header = ["Method", "Rounds", "Clients", "Effective clients (mean / min)", "Weight range", "Mean sim spread"]
    body = [[label(r["method"]), str(r["rounds"]), str(r["clients"]),
             f"{_num(r['mean_effective_clients'])} / {_num(r['min_effective_clients'])}",
             f"{_num(r['min_weight'], 3)} – {_num(r['max_weight'], 3)}", _num(r["mean_similarity_spread"], 4)]
            for r in rows]
    return header, body
