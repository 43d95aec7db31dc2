"""Table 2 analogue (every task) and the across-task aggregate, as rows, CSV and Markdown."""

from __future__ import annotations

import csv
import io
import math

import numpy as np

from fdrl.config import ReportSection, format_value
from fdrl.evaluation.metrics import (
    STABILITY_STATISTICS,
    Interval,
    aggregate_across_tasks,
    change_interval,
    effective_clients_per_round,
    relative_change,
    saturated,
    similarity_spread,
    stability,
)
from fdrl.evaluation.results import DIAGNOSTICS, Curves

METHOD_LABELS = {"fdrl": "F-DRL (ours)", "fedavg": "FedAvg", "centralized": "Centralized", "local": "Local",
                 "raw": "Raw states"}

TABLE2_COLUMNS = ("task", "method", "seeds", "checkpoints", "window", "final_success", "mean_seed_std",
                  "auc_of_std", "std_of_auc", "d_mean_seed_std_vs_fedavg", "d_auc_of_std_vs_fedavg",
                  "d_std_of_auc_vs_fedavg", "d_mean_seed_std_vs_fedavg_low", "d_mean_seed_std_vs_fedavg_high",
                  "d_std_of_auc_vs_fedavg_low", "d_std_of_auc_vs_fedavg_high", "bootstrap_samples", "saturated",
                  "no_success")
"""Columns of ``tables/stability.csv``; ``*_low``/``*_high``: 95% bootstrap interval of the change (fdrl rows)."""
NO_INTERVAL = Interval(math.nan, math.nan, math.nan, 0)


def label(method: str) -> str:
    return METHOD_LABELS.get(method, method)


def stability_table(curves: dict[tuple[str, str], Curves], methods: list[str], tasks: list[str],
                    cfg: ReportSection, seed: int = 0) -> list[dict]:
    """One row per (task, method) with Table 2's metrics; ``fdrl`` rows carry the relative change (%) of each
    std metric against ``fedavg`` on the same task (negative = more stable) and, for mean seed std and std of AUC,
    its 95% bootstrap interval over seeds (``change_interval``, ``cfg.bootstrap_samples`` resamples seeded from
    ``seed``); ``saturated`` flags tasks where every method reached ``cfg.saturation_threshold`` early (section 4.4
    omits those from Table 2), ``no_success`` tasks where no method succeeded at any checkpoint (their stds are 0
    and say nothing either)."""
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
            row["bootstrap_samples"] = cfg.bootstrap_samples if ref else 0
            for k in STABILITY_STATISTICS:
                ci = change_interval(c.success, curves[("fedavg", task)].success, k, cfg.stability_window,
                                     cfg.std_ddof, cfg.bootstrap_samples, seed) if ref else NO_INTERVAL
                row[f"d_{k}_vs_fedavg_low"], row[f"d_{k}_vs_fedavg_high"] = ci.low, ci.high
            rows.append(row)
    return rows


def noise_note(bootstrap_samples: int, seed: int) -> str:
    """What ``noise_cells``' intervals are (the run report and the study's README)."""
    return ("Is F-DRL's change against FedAvg more than noise? 95% percentile-bootstrap interval over seeds of the "
            f"relative change: {bootstrap_samples} resamples (`report.bootstrap_samples`, seeded from `run.seed` "
            f"= {seed}), each drawing seeds with replacement independently within each method and computing "
            "the metric of both; resamples where FedAvg's metric is 0 are left out (the change is undefined). "
            "'beyond noise' = the interval excludes 0. With 3 seeds a method has only 10 distinct resamples: the "
            "interval is coarse and a 'within noise' verdict is the expected one unless the difference is large.")


def noise_cells(rows: list[dict]) -> Cells:
    """Per task, F-DRL's change against FedAvg in mean seed std and std of AUC with its 95% bootstrap interval,
    and whether the interval excludes 0 (more than noise)."""
    header = ["Task", "Seeds (F-DRL / FedAvg)", "Δ mean seed std [95% CI]", "Δ std of AUC [95% CI]"]
    seeds = {(r["task"], r["method"]): r["seeds"] for r in rows}
    body = []
    for r in rows:
        if r["method"] != "fdrl" or ("fedavg" not in {m for t, m in seeds if t == r["task"]}):
            continue
        body.append([r["task"], f"{r['seeds']} / {seeds[(r['task'], 'fedavg')]}",
                     *(_interval(r, k) for k in STABILITY_STATISTICS)])
    return header, body


def _interval(row: dict, key: str) -> str:
    change, low, high = (row.get(f"d_{key}_vs_fedavg{end}", math.nan) for end in ("", "_low", "_high"))
    shown = [number(v, 0, signed=True) for v in (change, low, high)]
    if math.isnan(low) or math.isnan(high):
        return f"{shown[0]}% [–]"
    verdict = "lower, beyond noise" if high < 0 else "higher, beyond noise" if low > 0 else "within noise"
    return f"{shown[0]}% [{shown[1]}, {shown[2]}] {verdict}"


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


def number(value: float | None, digits: int = 2, signed: bool = False) -> str:
    """``value`` with ``digits`` decimals (and a sign with ``signed``); an en dash for none or NaN."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    return f"{value:+.{digits}f}" if signed else f"{value:.{digits}f}"


def _flag(row: dict) -> str:
    return " (saturated)" if row["saturated"] else " (no success)" if row["no_success"] else ""


Cells = tuple[list[str], list[list[str]]]
"""A rendered table: header and body rows of strings (``markdown_table`` / the HTML report render it)."""


def stability_cells(rows: list[dict]) -> Cells:
    """Table 2 analogue: one block per task, fdrl's relative change vs FedAvg in parentheses."""
    header = ["Task", "Method", "Seeds", "Final success (%)", "Mean seed std ↓", "AUC of std ↓", "Std of AUC ↓"]
    body, previous = [], None
    for r in rows:
        task = r["task"] + _flag(r) if r["task"] != previous else ""
        previous = r["task"]
        cells = [number(r[k]) + _delta(r.get(f"d_{k}_vs_fedavg")) if r["seeds"] > 1 else "n/a (1 seed)"
                 for k in ("mean_seed_std", "auc_of_std", "std_of_auc")]
        body.append([task, label(r["method"]), str(r["seeds"]), number(r["final_success"]), *cells])
    return header, body


WIDE_TABLE_TASKS = 7
"""Up to this many downstream tasks (the paper's seven) the report shows Table 2's long form (a block of methods
per task); beyond it, ``task_summary_cells``' one row per task (the long form stays in ``tables/stability.md``)."""


def table2_cells(rows: list[dict]) -> Cells:
    """The report's Table 2: ``stability_cells`` up to ``WIDE_TABLE_TASKS`` tasks, else ``task_summary_cells``."""
    return stability_cells(rows) if len({r["task"] for r in rows}) <= WIDE_TABLE_TASKS else task_summary_cells(rows)


def task_summary_cells(rows: list[dict]) -> Cells:
    """Table 2 at 10+ tasks: one row per task, one column per method, each cell ``final success / mean seed std``
    (F-DRL's with its relative change in mean seed std against FedAvg), so fifty tasks are fifty rows."""
    methods = list(dict.fromkeys(r["method"] for r in rows))
    header = ["Task", *(f"{label(m)}: final % / mean seed std" for m in methods)]
    by_task: dict[str, dict[str, dict]] = {}
    for r in rows:
        by_task.setdefault(r["task"], {})[r["method"]] = r
    body = []
    for task, cells in by_task.items():
        body.append([task + _flag(next(iter(cells.values()))),
                     *(_summary_cell(cells[m]) if m in cells else "–" for m in methods)])
    return header, body


def _summary_cell(row: dict) -> str:
    spread = number(row["mean_seed_std"], 1) + _delta(row.get("d_mean_seed_std_vs_fedavg")) if row["seeds"] > 1 \
        else "n/a (1 seed)"
    return f"{number(row['final_success'], 1)} / {spread}"


def _delta(value: float | None) -> str:
    if value is None or math.isnan(value):
        return ""
    return f" ({number(value, 0, signed=True)}% vs FedAvg)"


def aggregate_cells(rows: list[dict]) -> Cells:
    header = ["Method", "Tasks", "Runs per task", "IQM final success (%) [95% CI]", "Mean final success (%) [95% CI]"]
    body = [[label(r["method"]), str(r["tasks"]), str(r["runs"]),
             f"{number(r['iqm'], 1)} [{number(r['iqm_low'], 1)}, {number(r['iqm_high'], 1)}]",
             f"{number(r['mean'], 1)} [{number(r['mean_low'], 1)}, {number(r['mean_high'], 1)}]"] for r in rows]
    return header, body


def markdown_table(cells: Cells) -> str:
    header, body = cells
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in body]
    return "\n".join(lines) + "\n"


def weights_table(rounds: list) -> list[dict]:
    """Per pretraining method and seed: how selective the aggregation was (section 4.5), from its round logs."""
    rows = []
    for r in rounds:
        if r.weights is None:
            continue
        n_eff = effective_clients_per_round(r.weights)
        normalised = r.weights / r.weights.sum(axis=1, keepdims=True)
        spread = similarity_spread(r.similarity) if r.similarity is not None else None
        rows.append({"method": r.method, "seed": r.seed, "rounds": len(r.rounds), "clients": len(r.clients),
                     "mean_effective_clients": float(n_eff.mean()), "min_effective_clients": float(n_eff.min()),
                     "max_weight": float(normalised.max()), "min_weight": float(normalised.min()),
                     "mean_similarity_spread": float(spread.mean()) if spread is not None else math.nan})
    return rows


def weights_cells(rows: list[dict]) -> Cells:
    header = ["Method", "Seed", "Rounds", "Clients", "Effective clients (mean / min)", "Weight range",
              "Mean sim spread"]
    body = [[label(r["method"]), str(r["seed"]), str(r["rounds"]), str(r["clients"]),
             f"{number(r['mean_effective_clients'])} / {number(r['min_effective_clients'])}",
             f"{number(r['min_weight'], 3)} – {number(r['max_weight'], 3)}", number(r["mean_similarity_spread"], 4)]
            for r in rows]
    return header, body


def diagnostics_table(rounds: list) -> list[dict]:
    """The last logged round's held-out F_phi diagnostics per (method, seed, client) (``results.DIAGNOSTICS``)."""
    rows = []
    for r in rounds:
        for client, values in r.diagnostics.items():
            logged = [k for k in range(len(r.rounds)) if any(np.isfinite(v[k]) for v in values.values())]
            if not logged:
                continue
            last = logged[-1]
            rows.append({"method": r.method, "seed": r.seed, "client": client, "round": r.rounds[last],
                         **{k: float(values[k][last]) if k in values else math.nan for k in DIAGNOSTICS}})
    return rows


def diagnostics_cells(rows: list[dict]) -> Cells:
    header = ["Method", "Seed", "Client", "Round", "MSE ratio to trivial ↓", "Wrong-action accuracy ↑",
              "F_phi MSE", "Trivial MSE", "z std"]
    body = [[label(r["method"]), str(r["seed"]), r["client"], str(r["round"]), number(r["val_mse_ratio"], 3),
             number(r["val_wrong_action_accuracy"], 3), number(r["val_dynamics"], 4),
             number(r["val_trivial_dynamics"], 4), number(r["val_z_std"], 3)] for r in rows]
    return header, body


def final_fit_table(fits: list) -> list[dict]:
    """Per (method, seed, client): the held-out diagnostics before and after the final F_phi fit."""
    rows = []
    for fit in fits:
        for client in fit.before.keys() | fit.after.keys():
            row = {"method": fit.method, "seed": fit.seed, "client": client, "epochs": fit.epochs}
            for when, values in (("before", fit.before.get(client, {})), ("after", fit.after.get(client, {}))):
                row |= {f"{when}_{k}": values.get(k, math.nan) for k in DIAGNOSTICS}
            rows.append(row)
    return sorted(rows, key=lambda r: (r["method"], r["seed"], r["client"]))


def final_fit_cells(rows: list[dict]) -> Cells:
    header = ["Method", "Seed", "Client", "Epochs", "MSE ratio before → after ↓", "Wrong-action acc. before → after ↑"]
    body = [[label(r["method"]), str(r["seed"]), r["client"], str(r["epochs"]),
             f"{number(r['before_val_mse_ratio'], 3)} → {number(r['after_val_mse_ratio'], 3)}",
             f"{number(r['before_val_wrong_action_accuracy'], 3)} → {number(r['after_val_wrong_action_accuracy'], 3)}"]
            for r in rows]
    return header, body


def deviation_cells(settings: list, with_paper: bool) -> Cells:
    """``fdrl.config.Setting``s as a table: key, value in force (and the paper's), source, effect."""
    header = ["Key", "Value", *(["Paper"] if with_paper else []), "Source", "Effect"]
    body = [[s.key, format_value(s.value), *([format_value(s.paper)] if with_paper else []), s.source,
             s.effect if s.of_the_method else f"{s.effect} (not a deviation of the method)"] for s in settings]
    return header, body
