"""The study README's figures and per-arm tables (``fdrl.evaluation.study_report`` puts them in order).

- ``committed_curves``: only the seeds of committed train chunks (their manifests), so that a file a chunk left
  before its manifest was written never enters a figure or a test;
- the Fig. 4 analogue (``fig4_lines``): one panel per task, one line per arm, mean success with its 95% CI over
  seeds, an arm with fewer seeds than ``rl.seeds`` labelled with its count; the numbers behind it in
  ``figures/learning_curves.csv``;
- across tasks (``aggregate_lines``): rliable's IQM of the per-seed AUCs with its stratified-bootstrap 95% CI
  (``metrics.aggregate_across_tasks``) and the performance profile (``statistics.performance_profile``), for every
  arm with committed results on every downstream task (each with the seeds it has on all of them), as a table and
  ``figures/aggregate.png``;
- the Fig. 5 analogue (``fig5_lines``): the aggregation-weight heat map of each federated arm
  (``figures/aggregation_weights_<arm>.png``; a study without arms keeps one figure of every method);
- the representation health per arm (``health_lines``): ``fdrl diagnose``'s verdict counts and headline numbers,
  read from ``diagnose/<arm>/`` (a study without arms: ``diagnose/``), and which pretrained arms have none yet.
"""

from __future__ import annotations

import statistics as stats
from pathlib import Path

import numpy as np

from fdrl.chunks import manifest_path, plan
from fdrl.config import PRETRAIN_METHODS, Config
from fdrl.evaluation import plots, tables
from fdrl.evaluation.metrics import aggregate_across_tasks
from fdrl.evaluation.report import WEIGHT_METHODS
from fdrl.evaluation.results import Curves, load_rounds
from fdrl.evaluation.statistics import performance_profile, seed_auc
from fdrl.evaluation.study_questions import PROFILE_TAUS, interval_cell, profile_cells
from fdrl.io import read_csv, write_text
from fdrl.layout import RunLayout, pretrain_seeds, rl_seeds
from fdrl.study_arms import Study

PROFILE_GRID = tuple(float(t) for t in range(0, 101, 2))
"""Thresholds (% success) of the performance profile's figure (the table uses ``PROFILE_TAUS``)."""
HEALTH_CLIENT_COLUMNS = ("method", "seed", "client", "z_scale", "mse_ratio", "wrong_action_loss",
                         "wrong_action_chance", "wrong_action_form", "wrong_action_count")
HEALTH_SUMMARY_COLUMNS = ("method", "check", "unhealthy", "ok", "of", "verdicts", "threshold")
"""What the README reads of ``diagnose.csv`` and ``diagnose_summary.csv`` (``fdrl.diagnose.files``)."""


# ----------------------------------------------------------------------------- committed curves and labels


def committed_train_seeds(study: Study, root: Path) -> dict[tuple[str, str], set[int]]:
    """Per (arm, task), the RL seed indices of its committed train chunks (a manifest under ``chunks/``)."""
    out: dict[tuple[str, str], set[int]] = {}
    for chunk in plan(study):
        if chunk.kind == "train" and manifest_path(root, chunk).is_file():
            seeds = range(*chunk.seeds) if chunk.seeds is not None else rl_seeds(study.config)
            out.setdefault((chunk.name, chunk.task), set()).update(seeds)
    return out


def committed_curves(curves: dict[tuple[str, str], Curves], committed: dict[tuple[str, str], set[int]]
                     ) -> dict[tuple[str, str], Curves]:
    """``curves`` restricted to the committed seeds; a (arm, task) without any is left out."""
    out = {}
    for key, c in curves.items():
        keep = [i for i, s in enumerate(c.seeds) if s in committed.get(key, set())]
        if keep:
            out[key] = Curves(c.method, c.task, [c.seeds[i] for i in keep], c.steps, c.success[keep], c.returns[keep])
    return out


def arm_labels(curves: dict[tuple[str, str], Curves], arms: list[str], tasks: list[str], seeds: int,
               names: dict[str, str] | None = None) -> dict[str, str]:
    """Each arm's legend text: its name, and its seed count where it has fewer than ``seeds`` (per task where the
    counts differ), e.g. ``raw (3 of 5 seeds)`` or ``raw (reach-v3: 3, drawer-close-v3: 5 of 5 seeds)``."""
    names = names or {}
    out = {}
    for arm in arms:
        counts = {t: len(curves[(arm, t)].seeds) for t in tasks if (arm, t) in curves}
        name = names.get(arm, arm)
        if not counts or all(n == seeds for n in counts.values()):
            out[arm] = name
        elif len(set(counts.values())) == 1:
            out[arm] = f"{name} ({next(iter(counts.values()))} of {seeds} seeds)"
        else:
            out[arm] = f"{name} ({', '.join(f'{t}: {n}' for t, n in counts.items())} of {seeds} seeds)"
    return out


# ----------------------------------------------------------------------------- Fig. 4


def fig4_lines(curves: dict[tuple[str, str], Curves], arms: list[str], tasks: list[str], config: Config,
               figures: Path, names: dict[str, str] | None = None) -> list[str]:
    """The Fig. 4 section: the figure, its CSV, and which arms are partial or not drawn yet."""
    rcfg = config.report
    lines = ["## Fig. 4 analogue: learning curves", ""]
    if not curves:
        return lines + ["No train chunk committed yet.", ""]
    shown = [a for a in arms if any((a, t) in curves for t in tasks)]
    labels = arm_labels(curves, shown, tasks, config.rl.seeds, names)
    fig = plots.learning_curves(curves, shown, tasks, rcfg.ci_method, rcfg.bootstrap_samples, labels,
                                plots.arm_colors(arms))
    plots.save_png(fig, figures / "learning_curves.png")
    rows = plots.curve_rows(curves, shown, tasks, rcfg.ci_method, rcfg.bootstrap_samples)
    write_text(figures / "learning_curves.csv", tables.to_csv(rows, plots.CURVE_COLUMNS))
    partial = [labels[a] for a in shown if labels[a] != (names or {}).get(a, a)]
    missing = [a for a in arms if a not in shown]
    lines += ["![Learning curves](figures/learning_curves.png)", "",
              f"*Success rate vs environment steps: mean over seeds, shaded 95% CI ({rcfg.ci_method}); one panel per "
              f"task, one line per arm with committed train chunks; the numbers: `figures/learning_curves.csv`.*", ""]
    if partial:
        lines += ["Partial (fewer than the protocol's " + f"{config.rl.seeds} seeds): " + "; ".join(partial) + ".", ""]
    if missing:
        lines += ["Not drawn (no train chunk committed yet): " + ", ".join(f"`{a}`" for a in missing) + ".", ""]
    return lines


# ----------------------------------------------------------------------------- IQM and performance profile


def arm_scores(curves: dict[tuple[str, str], Curves], arms: list[str], tasks: list[str]
               ) -> tuple[dict[str, np.ndarray], list[str]]:
    """Per arm with results on every task, its per-seed AUCs ``[seeds, tasks]`` (``statistics.seed_auc``) over the
    seeds it has on all of them; and the arms left out because some task has none."""
    scores, left_out = {}, []
    for arm in arms:
        have = [curves.get((arm, t)) for t in tasks]
        if not any(have):
            continue
        seeds = sorted(set.intersection(*(set(c.seeds) for c in have))) if all(have) else []
        if not seeds:
            left_out.append(arm)
            continue
        scores[arm] = np.stack([seed_auc(c.success[[c.seeds.index(s) for s in seeds]]) for c in have], axis=1)
    return scores, left_out


def aggregate_lines(curves: dict[tuple[str, str], Curves], arms: list[str], tasks: list[str], config: Config,
                    figures: Path, names: dict[str, str] | None = None) -> list[str]:
    """IQM and performance profile across the downstream tasks: the table and ``figures/aggregate.png``."""
    rcfg, seed = config.report, config.run.seed
    lines = ["## Across tasks: IQM and performance profile", ""]
    scores, left_out = arm_scores(curves, arms, tasks)
    if not scores:
        return lines + ["No arm has committed results on every downstream task (" + ", ".join(tasks) + ") yet.", ""]
    iqm = aggregate_across_tasks(scores, reps=rcfg.bootstrap_samples, seed=seed)
    table = performance_profile(scores, PROFILE_TAUS, reps=rcfg.bootstrap_samples, seed=seed)
    grid = performance_profile(scores, PROFILE_GRID, reps=rcfg.bootstrap_samples, seed=seed)
    labels = {a: (names or {}).get(a, a) for a in scores}
    plots.save_png(plots.aggregate_figure(iqm, grid, labels, plots.arm_colors(arms)), figures / "aggregate.png")
    header = ["Arm", "Seeds x tasks", "IQM of AUC [95% CI]", "Mean of AUC [95% CI]",
              *(f"P(AUC > {t:g})" for t in PROFILE_TAUS)]
    body = []
    for arm in scores:
        i, p = iqm[arm], table[arm]
        body.append([f"`{arm}`", f"{i.runs} x {i.tasks}", interval_cell(i.iqm, i.iqm_low, i.iqm_high),
                     interval_cell(i.mean, i.mean_low, i.mean_high), *profile_cells(p)])
    lines += [f"rliable (Agarwal et al. 2021) over the per-seed AUCs (mean success over every checkpoint, %) of "
              f"{', '.join(tasks)}: the interquartile mean and the mean with stratified-bootstrap 95% CIs (seeds "
              f"resampled within each task, {rcfg.bootstrap_samples} resamples, seeded from `run.seed`), and the "
              "performance profile, the fraction of (seed, task) AUCs above each threshold, with its band. Every arm "
              "with committed results on every task enters, with the seeds it has on all of them (an arm's seed "
              "count is its own: a partial arm's interval is wider).", "",
              tables.markdown_table((header, body)), "",
              "![IQM and performance profile](figures/aggregate.png)", "",
              "*Left: IQM of per-seed AUC with its 95% CI per arm; right: performance profiles with 95% bands.*", ""]
    if left_out:
        lines += ["Not in the aggregate (no committed results on some task yet): "
                  + ", ".join(f"`{a}`" for a in left_out) + ".", ""]
    return lines


# ----------------------------------------------------------------------------- Fig. 5


def fig5_lines(study: Study, layout: RunLayout, manifests: dict[str, dict], figures: Path) -> list[str]:
    """The Fig. 5 section: the weights table over every seed; one heat map per federated arm (with arms), or one
    figure of every method (without)."""
    lines = ["## Fig. 5 analogue: aggregation weights", ""]
    seeds = pretrain_seeds(study.config)
    weighted = [a.name for m in WEIGHT_METHODS for a in study.arms if a.method == m
                and (not study.has_arms or f"pretrain/{a.name}" in manifests)]
    every_seed = [r for m in weighted for k in seeds if (r := load_rounds(layout, m, k)).weights is not None]
    first = [r for r in every_seed if r.seed == seeds[0]]
    if not first:
        return lines + ["No pretraining of " + " or ".join(WEIGHT_METHODS) + " committed yet.", ""]
    lines += [tables.markdown_table(tables.weights_cells(tables.weights_table(every_seed))), ""]
    caption = (f"*Aggregation weights per round (pretraining seed {seeds[0]}), clients sorted by mean weight; right: "
               "effective clients 1/Σw² and the spread of sim_i.*")
    if not study.has_arms:
        plots.save_png(plots.weight_heatmap(first), figures / "aggregation_weights.png")
        return lines + ["![Aggregation weights](figures/aggregation_weights.png)", "", caption, ""]
    for r in first:
        name = f"aggregation_weights_{r.method}.png"
        plots.save_png(plots.weight_heatmap([r]), figures / name)
        lines += [f"![Aggregation weights of {r.method}](figures/{name})", ""]
    waiting = [a.name for m in WEIGHT_METHODS for a in study.arms if a.method == m and a.name not in weighted]
    lines += [caption, ""]
    if waiting:
        lines += ["No pretraining committed yet: " + ", ".join(f"`{a}`" for a in waiting) + ".", ""]
    return lines


# ----------------------------------------------------------------------------- fdrl diagnose per arm


def health_directory(root: Path, arm: str, has_arms: bool) -> Path:
    """Where ``fdrl diagnose`` wrote an arm's files: ``diagnose/<arm>/`` (``fdrl.diagnose.study_tree``); in a study
    without arms (every method in one) the run-directory ``diagnose/``, else the tree's root (where
    ``fdrl diagnose results/table2 --out results/table2`` put them)."""
    if has_arms:
        return root / "diagnose" / arm
    return root / "diagnose" if (root / "diagnose" / "diagnose.csv").is_file() else root


def read_health(root: Path, arm: str, has_arms: bool) -> tuple[list[dict], list[dict]] | None:
    """An arm's ``diagnose.csv`` and ``diagnose_summary.csv`` rows, or None when it has not been diagnosed."""
    directory = health_directory(root, arm, has_arms)
    clients, summary = directory / "diagnose.csv", directory / "diagnose_summary.csv"
    if not (clients.is_file() and summary.is_file()):
        return None
    fix = f"; rerun `fdrl diagnose {root}`"
    rows = read_csv(clients, HEALTH_CLIENT_COLUMNS, fix), read_csv(summary, HEALTH_SUMMARY_COLUMNS, fix)
    if not has_arms:  # one directory of every method: this arm's rows
        rows = tuple([r for r in part if r["method"] == arm] for part in rows)
    return rows if rows[0] and rows[1] else None


def chance_label(form: str, count: int) -> str:
    """ln 2 (eq 7) or ln(K + 1) (InfoNCE over K wrong actions), as ``fdrl.diagnose.verdicts.chance_name``."""
    return "ln 2" if form == "paper" else f"ln {count + 1}"


def health_cells(arm: str, clients: list[dict], summary: list[dict]) -> list[str]:
    """One arm's headline row: pairs, input scale, F_phi against the trivial predictor, wrong-action loss against
    chance, client encoders, effective clients (counts from the verdicts, medians over the clients' rows)."""
    checks = {r["check"]: r for r in summary}

    def count(check: str, key: str = "ok") -> str:
        r = checks.get(check)
        return f"{r[key]} of {r['of']}" if r else "–"

    def verdicts(check: str) -> str:
        return checks[check]["verdicts"] if check in checks else "–"

    scale = [float(r["z_scale"]) for r in clients]
    ratio = [float(r["mse_ratio"]) for r in clients]
    loss = [float(r["wrong_action_loss"]) for r in clients]
    chance = float(clients[0]["wrong_action_chance"])
    label = chance_label(clients[0]["wrong_action_form"], int(clients[0]["wrong_action_count"]))
    seeds, names = {r["seed"] for r in clients}, {r["client"] for r in clients}
    return [f"`{arm}`", f"{len(seeds)} x {len(names)}",
            f"{stats.median(scale):.3g} [{min(scale):.3g}–{max(scale):.3g}]", count("input scale"),
            count("F_phi vs trivial"), f"{stats.median(ratio):.3g}",
            f"{stats.median(loss):.3g} = {stats.median(loss) / chance:.2f} x {label}", verdicts("wrong-action loss"),
            verdicts("client encoders"), verdicts("effective clients")]


HEALTH_HEADER = ["Arm", "Seeds x clients", "‖z(s)‖ / ‖s‖: median [range]", "Scale within 0.5-2x",
                 "F_phi beats z(s') ~ z(s)", "F_phi MSE ratio: median", "Wrong-action loss: median",
                 "Wrong-action verdicts (count)", "Client encoders (seeds)", "Effective clients (seeds)"]


def health_lines(study: Study, root: Path, manifests: dict[str, dict]) -> list[str]:
    """The per-arm ``fdrl diagnose`` section: headline numbers, every verdict count, the arms not diagnosed yet."""
    lines = ["## Representation health per arm (`fdrl diagnose`)", ""]
    pretrained = [a.name for a in study.arms if a.method in PRETRAIN_METHODS]
    if not pretrained:
        return lines + ["No arm pretrains a representation.", ""]
    found = {arm: rows for arm in pretrained if (rows := read_health(root, arm, study.has_arms)) is not None}
    writes = "`diagnose/<arm>/`" if study.has_arms else "`diagnose/`"
    where = "this directory" if not study.has_arms and health_directory(root, "", False) == root else writes
    if found:
        lines += [f"Held out, per (seed, client) of each pretrained arm, read from {where} (`diagnose.md` there: every "
                  "number, per client and seed, and the thresholds' reasons). Scale within 0.5-2x and F_phi beats the "
                  "trivial predictor: healthy (seed, client) pairs of all; wrong-action loss: median over the pairs "
                  "against its chance value; encoders and effective clients: one verdict per seed.", "",
                  tables.markdown_table((HEALTH_HEADER, [health_cells(a, *rows) for a, rows in found.items()])), "",
                  "Every verdict count (`diagnose_summary.csv`):", "",
                  tables.markdown_table((["Arm", "Check", "Unhealthy", "Verdicts (count)", "Threshold"],
                                         [[f"`{arm}`", r["check"], f"{r['unhealthy']} of {r['of']}", r["verdicts"],
                                           r["threshold"]] for arm, (_, summary) in found.items()
                                          for r in summary])), ""]
    committed = [a for a in pretrained if a not in found and f"pretrain/{a}" in manifests]
    waiting = [a for a in pretrained if a not in found and a not in committed]
    if committed:
        lines += ["Not diagnosed yet, pretraining committed: " + ", ".join(f"`{a}`" for a in committed)
                  + " (`fdrl diagnose <this directory>` writes " + writes + ").", ""]
    if waiting:
        lines += ["Not diagnosed yet, pretraining not committed: " + ", ".join(f"`{a}`" for a in waiting) + ".", ""]
    free = [a.name for a in study.arms if a.method not in PRETRAIN_METHODS]
    if free:
        lines += ["No pretrained representation to diagnose: " + ", ".join(f"`{a}`" for a in free) + ".", ""]
    return lines

