"""Our Table 2 beside the paper's: the paper's numbers as data, and which of our cells differ from them.

The paper's Table 2 (final success, mean seed std and AUC std per task and method, section 4.4) lives in
``results/paper/table2.csv``. Both the study's README (``fdrl.evaluation.study_report``) and every run's report
(``fdrl.evaluation.report``) put our stability rows (``fdrl.evaluation.tables.stability_table``) beside it with
``comparison``, which also lists the cells that differ beyond ``TOLERANCE`` and the pairs of methods that ours
orders the other way round from the paper (its claim: F-DRL's mean seed std is below the other methods').
"""

from __future__ import annotations

from pathlib import Path

from fdrl.errors import DataError
from fdrl.evaluation import tables
from fdrl.evaluation.tables import number
from fdrl.io import read_csv

PAPER_TABLE = Path(__file__).resolve().parent / "paper_table2.csv"  # package data; results/paper/table2.csv links here
"""The paper's Table 2 as data: task, method, final_success, mean_seed_std, auc_std."""

PAPER_COLUMNS = ("task", "method", "final_success", "mean_seed_std", "auc_std")

TOLERANCE = {"final_success": (10.0, 0.0), "mean_seed_std": (2.5, 0.5), "auc_std": (70.0, 0.5)}
"""A cell differs from the paper when |ours - paper| > max(absolute, relative x paper): 10 points of final
success; for the stds half the paper's value, at least 2.5 points (70 = 28 x 2.5 for the AUC). A rough band
for "worth a sentence", not a statistical test: with 3 seeds a seed std moves by several points."""

METRICS = (("final_success", "Final success (%)", "final_success"),
           ("mean_seed_std", "Mean seed std", "mean_seed_std"),
           ("auc_std", "AUC std", "auc_of_std"))
"""(paper column, label, our stability-table key)."""

HEADER = ["Task", "Method", "Seeds", "Final success (%)", "Mean seed std ↓", "AUC std ↓", "Std of AUC (ours)",
          "Window"]
"""Columns of ``comparison``'s table."""

CELL_NOTE = ("Each cell: ours / paper. AUC std is the paper's \"AUC Std\" (the sum of the per-checkpoint seed std "
             "over the window, 28 x the mean seed std at 40 checkpoints); std of AUC is the text's definition (the "
             "std across seeds of each seed's area), which the paper does not print.")


def read_paper_table(path: Path = PAPER_TABLE) -> dict[tuple[str, str], dict[str, float]]:
    """``(task, method) -> {final_success, mean_seed_std, auc_std}`` from the paper's Table 2 file."""
    try:
        rows = read_csv(path, PAPER_COLUMNS)
        return {(r["task"], r["method"]): {k: float(r[k]) for k in PAPER_COLUMNS[2:]} for r in rows}
    except FileNotFoundError:
        raise DataError(f"the paper's Table 2 file {path} does not exist") from None
    except ValueError as exc:
        raise DataError(f"{path} has a malformed number ({exc})") from None


def differs(metric: str, ours: float, paper: float) -> bool:
    absolute, relative = TOLERANCE[metric]
    return abs(ours - paper) > max(absolute, relative * abs(paper))


def tolerance_text() -> str:
    """The rule that makes a cell differ, in one sentence (for the documents that list the differences)."""
    bands = ", ".join(f"{k} {a:g} / {r:.0%}" for k, (a, r) in TOLERANCE.items())
    return (f"A cell differs when |ours - paper| > max(absolute, relative x paper) ({bands}), or when ours orders "
            "F-DRL's mean seed std against another method the other way round from the paper.")


def comparison(methods: list[str], tasks: list[str], rows: list[dict],
               paper: dict[tuple[str, str], dict[str, float]]) -> tuple[list[list[str]], list[tuple[str, str]]]:
    """Table 2 ours beside the paper's (``HEADER``'s cells, one row per (task, method) that either has), and the
    differing cells ``(id, sentence)``; ``rows`` are ``tables.stability_table``'s."""
    ours = {(r["task"], r["method"]): r for r in rows}
    ordered = [m for m in ("centralized", "fedavg", "local", "fdrl") if m in methods]
    ordered += [m for m in methods if m not in ordered]
    body, differences = [], []
    for task in tasks:
        first = True
        for method in ordered:
            mine, theirs = ours.get((task, method)), paper.get((task, method))
            if mine is None and theirs is None:
                continue
            cells = [task if first else "", tables.label(method), str(mine["seeds"]) if mine else "–"]
            first = False
            for column, _, key in METRICS:
                value = mine[key] if mine else None
                reference = theirs[column] if theirs else None
                std_with_one_seed = mine is not None and column != "final_success" and mine["seeds"] < 2
                cells.append(("n/a (1 seed)" if std_with_one_seed else number(value)) + " / "
                             + (number(reference) if theirs else "not in paper"))
                if value is not None and reference is not None and not std_with_one_seed and \
                        differs(column, value, reference):
                    differences.append((f"{task}/{method}/{column}",
                                        f"{tables.label(method)} on {task}, {column}: ours {number(value)}, "
                                        f"paper {number(reference)}"))
            cells.append(number(mine["std_of_auc"]) if mine and mine["seeds"] > 1 else "–")
            cells.append(f"{mine['window']} of {mine['checkpoints']}" if mine else "not run yet")
            body.append(cells)
        differences += orderings(task, ours, paper)
    return body, differences


def orderings(task: str, ours: dict, paper: dict) -> list[tuple[str, str]]:
    """The paper's claim per task: is F-DRL's mean seed std below each other method's? Where ours orders a pair
    the other way, that is a difference too."""
    out = []
    for other in ("fedavg", "centralized", "local"):
        keys = [(task, "fdrl"), (task, other)]
        if not all(k in ours and k in paper for k in keys) or any(ours[k]["seeds"] < 2 for k in keys):
            continue
        theirs = paper[keys[0]]["mean_seed_std"] < paper[keys[1]]["mean_seed_std"]
        mine = ours[keys[0]]["mean_seed_std"] < ours[keys[1]]["mean_seed_std"]
        if theirs != mine:
            word = {True: "below", False: "not below"}
            out.append((f"{task}/fdrl-vs-{other}/mean_seed_std",
                        f"on {task} F-DRL's mean seed std is {word[mine]} {tables.label(other)}'s "
                        f"({number(ours[keys[0]]['mean_seed_std'])} vs {number(ours[keys[1]]['mean_seed_std'])}); "
                        f"in the paper it is {word[theirs]} "
                        f"({number(paper[keys[0]]['mean_seed_std'])} vs {number(paper[keys[1]]['mean_seed_std'])})"))
    return out
