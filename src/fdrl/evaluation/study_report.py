"""A study's README (``RESULTS/README.md``), regenerated from the committed results tree alone.

Table 2 with our numbers beside the paper's (``results/paper/table2.csv``), the chunk table (status, wall and
CPU hours, machine, commit), the total cost, the Fig. 4 and Fig. 5 analogues (figures under ``RESULTS/figures/``,
drawn by ``fdrl.evaluation.plots``) and "what differs from the paper and why": every differing cell starts as
*unexplained*; people explain it in ``RESULTS/explanations.md`` (a line ``- `<cell id>`: why``), which the README
includes and this module never writes. The README holds no time of its own generation: the same committed
files give the same bytes (a test regenerates it exactly).
"""

from __future__ import annotations

import csv
import hashlib
import math
import re
from pathlib import Path

from fdrl.config import PRETRAIN_METHODS, deviations, downstream_tasks
from fdrl.errors import DataError
from fdrl.evaluation import plots, tables
from fdrl.evaluation.report import WEIGHT_METHODS
from fdrl.evaluation.results import load_curves, load_final_fit, load_rounds
from fdrl.federation.seeds import pretrain_seeds
from fdrl.io import read_json, write_text

PAPER_TABLE = Path(__file__).resolve().parents[3] / "results" / "paper" / "table2.csv"
"""The paper's Table 2 as data: task, method, final_success, mean_seed_std, auc_std."""

PAPER_COLUMNS = ("task", "method", "final_success", "mean_seed_std", "auc_std")

TOLERANCE = {"final_success": (10.0, 0.0), "mean_seed_std": (2.5, 0.5), "auc_std": (70.0, 0.5)}
"""A cell differs from the paper when |ours - paper| > max(absolute, relative x paper): 10 points of final
success; for the stds half the paper's value, at least 2.5 points (70 = 28 x 2.5 for the AUC). A rough band
for "worth a sentence", not a statistical test: with 3 seeds a seed std moves by several points."""

_METRICS = (("final_success", "Final success (%)", "final_success"),
            ("mean_seed_std", "Mean seed std", "mean_seed_std"),
            ("auc_std", "AUC std", "auc_of_std"))
"""(paper column, label, our stability-table key)."""


def read_paper_table(path: Path = PAPER_TABLE) -> dict[tuple[str, str], dict[str, float]]:
    """``(task, method) -> {final_success, mean_seed_std, auc_std}`` from the paper's Table 2 file."""
    try:
        with open(path, newline="") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in PAPER_COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise DataError(f"{path} lacks column(s) {', '.join(missing)}")
            return {(r["task"], r["method"]): {k: float(r[k]) for k in PAPER_COLUMNS[2:]} for r in reader}
    except FileNotFoundError:
        raise DataError(f"the paper's Table 2 file {path} does not exist") from None
    except ValueError as exc:
        raise DataError(f"{path} has a malformed number ({exc})") from None


def explained_ids(text: str) -> set[str]:
    """Cell ids that ``explanations.md`` explains: every ``- `<id>`...`` list item."""
    return set(re.findall(r"^\s*[-*]\s+`([^`]+)`", text, flags=re.MULTILINE))


def _n(value: float | None, digits: int = 2) -> str:
    return "–" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def differs(metric: str, ours: float, paper: float) -> bool:
    absolute, relative = TOLERANCE[metric]
    return abs(ours - paper) > max(absolute, relative * abs(paper))


def _chunk_rows(chunks, manifests, study_sha256: str) -> tuple[list[list[str]], float, float]:
    body, wall, cpu = [], 0.0, 0.0
    for chunk in chunks:
        m = manifests.get(chunk.id)
        if m is None:
            body.append([f"`{chunk.id}`", "to run", ", ".join(chunk.depends) or "–", "", "", "", "", ""])
            continue
        status = "committed"
        if m.get("study_config_sha256") != study_sha256:
            status = "committed, **other study config** (rerun it)"
        wall += float(m.get("wall_s", 0.0))
        cpu += float(m.get("cpu_s", 0.0))
        mach = m.get("machine") or {}
        machine = f"{mach.get('usable_cores', '?')}/{mach.get('cpu_count', '?')} cores, {mach.get('cpu', '?')}"
        machine += f", {m.get('device', '?')}"
        git = m.get("git") or {}
        commit = (git.get("commit") or "no git")[:10] + (" (dirty)" if git.get("dirty") else "")
        attempts = int(m.get("attempts", 1))
        body.append([f"`{chunk.id}`", status + (f" ({attempts} attempts)" if attempts > 1 else ""),
                     ", ".join(chunk.depends) or "–", _n(m.get("wall_s", 0.0) / 3600), _n(m.get("cpu_s", 0.0) / 3600),
                     machine, f"`{commit}`", str(m.get("finished_utc", ""))])
    return body, wall, cpu


def _versions(manifests: dict[str, dict]) -> list[list[str]]:
    values: dict[str, set[str]] = {}
    for m in manifests.values():
        for name, version in (m.get("versions") or {}).items():
            values.setdefault(name, set()).add(str(version))
    return [[name, " / ".join(sorted(v))] for name, v in sorted(values.items())]


def _comparison(config, rows, paper) -> tuple[list[list[str]], list[tuple[str, str]]]:
    """Table 2 ours beside the paper's, and the differing cells ``(id, sentence)``."""
    ours = {(r["task"], r["method"]): r for r in rows}
    methods = [m for m in ("centralized", "fedavg", "local", "fdrl") if m in config.run.methods]
    methods += [m for m in config.run.methods if m not in methods]
    body, differences = [], []
    for task in downstream_tasks(config):
        first = True
        for method in methods:
            mine, theirs = ours.get((task, method)), paper.get((task, method))
            if mine is None and theirs is None:
                continue
            cells = [task if first else "", tables.label(method), str(mine["seeds"]) if mine else "–"]
            first = False
            for column, _, key in _METRICS:
                value = mine[key] if mine else None
                reference = theirs[column] if theirs else None
                std_with_one_seed = mine is not None and column != "final_success" and mine["seeds"] < 2
                cells.append(("n/a (1 seed)" if std_with_one_seed else _n(value)) + " / "
                             + (_n(reference) if theirs else "not in paper"))
                if value is not None and reference is not None and not std_with_one_seed and \
                        differs(column, value, reference):
                    differences.append((f"{task}/{method}/{column}",
                                        f"{tables.label(method)} on {task}, {column}: ours {_n(value)}, "
                                        f"paper {_n(reference)}"))
            cells.append(_n(mine["std_of_auc"]) if mine and mine["seeds"] > 1 else "–")
            cells.append(f"{mine['window']} of {mine['checkpoints']}" if mine else "not run yet")
            body.append(cells)
        differences += _orderings(task, ours, paper)
    return body, differences


def _orderings(task, ours, paper) -> list[tuple[str, str]]:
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
                        f"({_n(ours[keys[0]]['mean_seed_std'])} vs {_n(ours[keys[1]]['mean_seed_std'])}); "
                        f"in the paper it is {word[theirs]} "
                        f"({_n(paper[keys[0]]['mean_seed_std'])} vs {_n(paper[keys[1]]['mean_seed_std'])})"))
    return out


def study_readme(results: Path, paper_table: Path = PAPER_TABLE) -> str:
    """The README text of the study in ``results`` (writes its figures under ``results/figures/``)."""
    from fdrl.pipeline import open_run_dir
    from fdrl.study import plan

    config, layout = open_run_dir(Path(results))
    root = layout.root
    chunks = plan(config)
    manifests = {c.id: read_json(p) for c in chunks if (p := root / "chunks" / f"{c.id}.json").is_file()}
    tasks, methods, rcfg = downstream_tasks(config), config.run.methods, config.report
    curves = load_curves(layout, methods, tasks)
    rows = tables.stability_table(curves, methods, tasks, rcfg)
    paper = read_paper_table(paper_table)
    comparison, differences = _comparison(config, rows, paper)
    study_sha256 = hashlib.sha256(layout.config.read_bytes()).hexdigest()  # the committed bytes, not re-rendered
    chunk_body, wall, cpu = _chunk_rows(chunks, manifests, study_sha256)
    explanations_path = root / "explanations.md"
    explanations = explanations_path.read_text() if explanations_path.is_file() else ""
    explained = explained_ids(explanations)

    lines = [
        "# Table 2 reproduction study", "",
        "Generated by `fdrl report <this directory> --study` from the committed files of this directory only "
        "(and the paper's numbers in `results/paper/table2.csv`); do not edit it by hand: explanations go into "
        "`explanations.md`.", "",
        "## Protocol", "",
        f"Fixed before the run (`config.toml`, sha256 `{study_sha256[:16]}`): "
        f"{len(config.run.tasks)} clients ({', '.join(config.run.tasks)}) pretrain "
        f"{', '.join(m for m in methods if m in PRETRAIN_METHODS) or 'nothing'} for {config.federation.rounds} rounds "
        f"x {config.representation.local_epochs} local epochs ("
        + ("one pretraining per RL seed" if config.federation.pretrain_per_seed else "one pretraining for all seeds")
        + f"); downstream TD3 on {', '.join(tasks)} for {', '.join(methods)}: {config.rl.seeds} seeds x "
        f"{config.rl.total_steps} steps, {config.rl.eval_episodes} evaluation episodes every "
        f"{config.rl.eval_every} steps; window {rcfg.stability_window:.0%} of the checkpoints, std ddof "
        f"{rcfg.std_ddof}.", "",
        "## Table 2: ours / the paper's", "",
        "Each cell: ours / paper. AUC std is the paper's \"AUC Std\" (the sum of the per-checkpoint seed std over "
        "the window, 28 x the mean seed std at 40 checkpoints); std of AUC is the text's definition (the std "
        "across seeds of each seed's area), which the paper does not print.", "",
    ]
    header = ["Task", "Method", "Seeds", "Final success (%)", "Mean seed std ↓", "AUC std ↓", "Std of AUC (ours)",
              "Window"]
    lines += [tables.markdown_table((header, comparison)) if comparison else "No results yet.", ""]

    lines += ["## What differs from the paper and why", ""]
    absolute = ", ".join(f"{k} {a:g} / {r:.0%}" for k, (a, r) in TOLERANCE.items())
    lines += [f"A cell differs when |ours - paper| > max(absolute, relative x paper) ({absolute}), or when ours "
              "orders F-DRL's mean seed std against another method the other way round from the paper. Each "
              "difference is *unexplained* until `explanations.md` has a line ``- `<id>`: why``.", ""]
    if differences:
        lines += [f"- `{cell}`: {text} — " + ("explained below" if cell in explained else "**unexplained**")
                  for cell, text in differences]
    else:
        lines += ["No cell differs yet" + (" (no results committed)" if not rows else "") + "."]
    lines += ["", "### Explanations (`explanations.md`)", ""]
    lines += [explanations.rstrip() if explanations.strip() else "None written yet.", ""]

    lines += ["## Chunks", ""]
    lines += [f"{len(manifests)} of {len(chunks)} chunks committed; their cost: {wall / 3600:.2f} h wall, "
              f"{cpu / 3600:.2f} h CPU (the attempt that finished each chunk; CPU = the process and its worker "
              "processes).", ""]
    lines += [tables.markdown_table((["Chunk", "Status", "Needs", "Wall (h)", "CPU (h)", "Machine", "Commit",
                                      "Finished (UTC)"], chunk_body)), ""]

    figures = root / "figures"
    lines += ["## Fig. 4 analogue: learning curves", ""]
    if curves:
        plots.save_png(plots.learning_curves(curves, methods, tasks, rcfg.ci_method, rcfg.bootstrap_samples),
                       figures / "learning_curves.png")
        lines += ["![Learning curves](figures/learning_curves.png)", "",
                  f"*Success rate vs environment steps: seed mean, shaded 95% CI ({rcfg.ci_method}); "
                  f"{len(curves)} (method, task) curves.*", ""]
    else:
        lines += ["No train chunk committed yet.", ""]

    lines += ["## Fig. 5 analogue: aggregation weights", ""]
    seeds = pretrain_seeds(config)
    every_seed = [load_rounds(layout, m, k) for m in WEIGHT_METHODS if m in methods for k in seeds]
    every_seed = [r for r in every_seed if r.weights is not None]
    rounds = [r for r in every_seed if r.seed == seeds[0]]
    if rounds:
        plots.save_png(plots.weight_heatmap(rounds), figures / "aggregation_weights.png")
        lines += [tables.markdown_table(tables.weights_cells(tables.weights_table(every_seed))), "",
                  "![Aggregation weights](figures/aggregation_weights.png)", "",
                  "*Aggregation weights per round (pretraining seed 0), clients sorted by mean weight; right: "
                  "effective clients 1/Σw² and the spread of sim_i.*", ""]
    else:
        lines += ["No pretraining of " + " or ".join(WEIGHT_METHODS) + " committed yet.", ""]

    lines += ["## Representation diagnostics: F_phi against the trivial predictor", ""]
    fits = [f for m in methods if m in PRETRAIN_METHODS for k in seeds if (f := load_final_fit(layout, m, k))]
    if fits:
        lines += ["Held-out (validation split) MSE of z(s, a) = F_phi(z(s), a) against z(s'), divided by that of the "
                  "trivial predictor z(s') ~ z(s) (below 1: F_phi beats it), and the wrong-action accuracy (0.5 = "
                  "chance), for the exported pair before and after the final F_phi fit "
                  "(`representation.final_dynamics_epochs`).", "",
                  tables.markdown_table(tables.final_fit_cells(tables.final_fit_table(fits))), ""]
    else:
        lines += ["No pretraining committed yet.", ""]

    lines += ["## Deviations from the paper", ""]
    found = deviations(config)
    lines += ["Generated from the config sources (`fdrl.config.deviations`): the values in force that differ from "
              "the paper's, for every method.", ""]
    lines += [tables.markdown_table(tables.deviation_cells(found.differs, True)) if found.differs
              else "None.", ""]

    versions = _versions(manifests)
    lines += ["## Versions", ""]
    lines += [tables.markdown_table((["Package", "Version (all chunks)"], versions)) if versions
              else "No chunk committed yet.", ""]
    return "\n".join(lines).rstrip() + "\n"


def write_study_readme(results: Path, paper_table: Path = PAPER_TABLE) -> Path:
    """Regenerate ``results/README.md`` (and its figures) from the committed files; returns its path."""
    path = Path(results) / "README.md"
    write_text(path, study_readme(results, paper_table))
    return path

