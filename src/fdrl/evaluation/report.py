"""The report of one run directory: ``report/index.md`` and a self-contained ``report/index.html``.

It reports whatever exists (a partial or still-running run gives a partial report) and can be rerun at any
time. Tables go to ``report/tables/*.csv|md``, figures to ``report/figures/*.png`` (embedded as base64 in
the HTML). Both documents are rendered from one list of sections, so they hold the same content.
"""

from __future__ import annotations

import base64
import hashlib
import html
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

from fdrl.config import PRETRAIN_METHODS, Config, deviations, downstream_tasks, to_toml
from fdrl.errors import DataError
from fdrl.evaluation import plots, tables
from fdrl.evaluation.paper import CELL_NOTE, HEADER, PAPER_TABLE, comparison, read_paper_table, tolerance_text
from fdrl.evaluation.results import FinalFit, Rounds, load_curves, load_final_fit, load_rounds
from fdrl.io import installed_versions, read_csv, read_json, write_json, write_text
from fdrl.layout import RunLayout, pretrain_seeds
from fdrl.progress import NULL_PROGRESS, Progress

PACKAGES = ("fdrl", "torch", "numpy", "metaworld", "mujoco", "gymnasium", "minari", "flwr", "ray", "rliable",
            "matplotlib", "safetensors")
_STAGE_ORDER = ("collect", "pretrain", "train", "report")
DIAGNOSE_FILES = ("diagnose_summary.csv", "diagnose.md")
DIAGNOSE_COLUMNS = ("method", "check", "unhealthy", "of", "verdicts", "example", "threshold")
"""What the report reads of ``fdrl diagnose``'s output in ``RUN_DIR/diagnose`` (``fdrl.diagnose.files.FILES``)."""
WEIGHT_METHODS = ("fdrl", "fedavg")
"""Methods shown in the Fig. 5 analogue: ours and FedAvg for contrast (centralized has no aggregation)."""


@dataclass
class Section:
    """One titled part of the report: text paragraphs, tables (cells), images (paths) and code, in order."""

    title: str
    blocks: list[tuple[str, object]] = field(default_factory=list)

    def text(self, value: str) -> Section:
        self.blocks.append(("text", value))
        return self

    def table(self, cells: tables.Cells) -> Section:
        self.blocks.append(("table", cells))
        return self

    def image(self, path: Path, caption: str) -> Section:
        self.blocks.append(("image", (path, caption)))
        return self

    def code(self, value: str) -> Section:
        self.blocks.append(("code", value))
        return self

    def collapsed(self, summary: str, cells: tables.Cells) -> Section:
        """A table shown folded under ``summary`` (HTML ``<details>``, in the Markdown too): detail, not results."""
        self.blocks.append(("details", (summary, cells)))
        return self


def package_versions() -> dict[str, str]:
    """Python, the platform and the version of every package of ``PACKAGES`` (the report's and manifests')."""
    return {"python": platform.python_version(), "platform": platform.platform()} | installed_versions(PACKAGES)


def stage_status(layout: RunLayout) -> tuple[list[str], dict[str, float], dict[str, dict]]:
    """Completed stage markers, the wall time per stage (``stages/timing.json``) and its CPU time, load and
    machine (``stages/cost.json``, ``fdrl.pipeline.record_stage_time``; absent for stages run before it existed)."""
    stages = layout.root / "stages"
    done = sorted(p.stem for p in stages.glob("*.done") if p.stem != "report") if stages.is_dir() else []
    timing_path, cost_path = stages / "timing.json", stages / "cost.json"
    timing = read_json(timing_path) if timing_path.is_file() else {}
    cost = read_json(cost_path) if cost_path.is_file() else {}
    return done, {str(k): float(v) for k, v in timing.items()}, {str(k): dict(v) for k, v in cost.items()}


def inputs_fingerprint(layout: RunLayout) -> str:
    """A hash of every file the report reads (name, size, mtime): it changes whenever a stage writes."""
    root = layout.root
    paths = [layout.config, *root.glob("rl/*/*/seed*/results.csv"), *root.glob("pretrain/*/seed*/rounds/round_*.json"),
             *root.glob("pretrain/*/seed*/final_fit.json"), *(layout.diagnose / name for name in DIAGNOSE_FILES),
             *(p for p in root.glob("stages/*.done") if p != layout.stage_marker("report"))]
    return files_fingerprint(root, paths)


def files_fingerprint(root: Path, paths: list[Path]) -> str:
    """A hash of the names (relative to ``root``), sizes and mtimes of those of ``paths`` that exist."""
    digest = hashlib.sha256()
    for path in sorted(p for p in paths if p.is_file()):
        stat = path.stat()
        digest.update(f"{path.relative_to(root).as_posix()}:{stat.st_size}:{stat.st_mtime_ns}\n".encode())
    return digest.hexdigest()


def report_is_current(layout: RunLayout) -> bool:
    """True when the report exists and no input changed since it was written (a rerun would do no work)."""
    marker = layout.stage_marker("report")
    return (marker.is_file() and (layout.report / "index.html").is_file()
            and marker.read_text().strip() == inputs_fingerprint(layout))


@dataclass
class Pretraining:
    """What the pretraining stages left: round logs and final-fit records per (method, seed) that exist."""

    rounds: list[Rounds]
    fits: list[FinalFit]

    @property
    def weight_rounds(self) -> list[Rounds]:
        """Fig. 5's rows: every pretraining seed of ours and FedAvg that logged weights."""
        return [r for m in WEIGHT_METHODS for r in self.rounds if r.method == m and r.weights is not None]


def load_pretraining(config: Config, layout: RunLayout) -> Pretraining:
    """Every pretraining seed (``pretrain_seeds``) of every pretrained method in ``run.methods``."""
    keys = [(m, k) for m in PRETRAIN_METHODS if m in config.run.methods for k in pretrain_seeds(config)]
    rounds = [r for r in (load_rounds(layout, m, k) for m, k in keys) if r.rounds]
    fits = [f for f in (load_final_fit(layout, m, k) for m, k in keys) if f is not None]
    return Pretraining(rounds, fits)


def _write_table(directory: Path, name: str, rows: list[dict], cells: tables.Cells,
                 columns: tuple[str, ...] | None = None) -> None:
    write_text(directory / f"{name}.csv", tables.to_csv(rows, columns))
    write_text(directory / f"{name}.md", tables.markdown_table(cells))


def write_report(config: Config, layout: RunLayout, progress: Progress = NULL_PROGRESS) -> Path:
    """Build every table and figure from the run directory's files and write ``report/index.{md,html}``.

    Curves and tables cover the tasks that train TD3 (``downstream_tasks``); the representation sections cover
    every pretraining seed. Returns the path of ``index.html``. Sections without data say so instead of failing.
    """
    start = time.perf_counter()
    fingerprint = inputs_fingerprint(layout)  # before reading: a file written meanwhile makes the report stale
    out = layout.report
    figures, table_dir = out / "figures", out / "tables"
    methods, tasks, rcfg = config.run.methods, downstream_tasks(config), config.report
    progress.start("report", 5)

    curves = load_curves(layout, methods, tasks)
    stability_rows = tables.stability_table(curves, methods, tasks, rcfg, seed=config.run.seed)
    aggregate_rows = tables.aggregate_table(curves, methods, tasks, rcfg.bootstrap_samples, config.run.seed)
    _write_table(table_dir, "stability", stability_rows, tables.stability_cells(stability_rows), tables.TABLE2_COLUMNS)
    _write_table(table_dir, "aggregate", aggregate_rows, tables.aggregate_cells(aggregate_rows))
    progress.advance("report")

    plots.save_png(plots.learning_curves(curves, methods, tasks, rcfg.ci_method, rcfg.bootstrap_samples),
                   figures / "learning_curves.png")
    progress.advance("report")

    pre = load_pretraining(config, layout)
    weight_rows = tables.weights_table([r for r in pre.rounds if r.weights is not None])
    _write_table(table_dir, "aggregation", weight_rows, tables.weights_cells(weight_rows))
    plots.save_png(plots.weight_heatmap(pre.weight_rounds), figures / "aggregation_weights.png")
    progress.advance("report")

    loss_figures = []
    for r in (r for r in pre.rounds if r.losses):
        path = figures / f"pretraining_losses_{r.method}_seed{r.seed}.png"
        plots.save_png(plots.pretraining_losses(r), path)
        loss_figures.append((r, path))
    diagnostic_figures = []
    for method in dict.fromkeys(r.method for r in pre.rounds if r.diagnostics):
        path = figures / f"representation_diagnostics_{method}.png"
        plots.save_png(plots.representation_diagnostics([r for r in pre.rounds if r.method == method]), path)
        diagnostic_figures.append((method, path))
    diagnostic_rows = tables.diagnostics_table(pre.rounds)
    fit_rows = tables.final_fit_table(pre.fits)
    _write_table(table_dir, "diagnostics", diagnostic_rows, tables.diagnostics_cells(diagnostic_rows))
    _write_table(table_dir, "final_fit", fit_rows, tables.final_fit_cells(fit_rows))
    progress.advance("report")

    done, timing, cost = stage_status(layout)
    data = ReportData(curves, stability_rows, aggregate_rows, weight_rows, pre, loss_figures, diagnostic_figures,
                      diagnostic_rows, fit_rows, done, timing, cost)
    sections = _sections(config, layout, data)
    write_text(out / "index.md", render_markdown(sections, out))
    write_text(out / "index.html", render_html(sections))
    d = deviations(config)
    write_json(out / "summary.json", {"stability": stability_rows, "aggregate": aggregate_rows,
                                      "aggregation": weight_rows, "diagnostics": diagnostic_rows,
                                      "final_fit": fit_rows, "deviations": [s.key for s in d.differs],
                                      "stages_done": done, "timing_s": timing, "cost": cost,
                                      "report_s": time.perf_counter() - start})
    write_text(layout.stage_marker("report"), fingerprint + "\n")
    progress.advance("report")
    progress.info(f"report: {len(curves)} (method, task) curves, {len(pre.weight_rounds)} weight logs -> {out}")
    return out / "index.html"


@dataclass
class ReportData:
    """Everything the sections show, read and computed once by ``write_report``."""

    curves: dict
    stability_rows: list[dict]
    aggregate_rows: list[dict]
    weight_rows: list[dict]
    pretraining: Pretraining
    loss_figures: list[tuple[Rounds, Path]]
    diagnostic_figures: list[tuple[str, Path]]
    diagnostic_rows: list[dict]
    fit_rows: list[dict]
    done: list[str]
    timing: dict[str, float]
    cost: dict[str, dict]


def _sections(config: Config, layout: RunLayout, data: ReportData) -> list[Section]:
    tasks = downstream_tasks(config)
    overview = Section("Run").text(
        f"Run directory `{layout.root}`: {len(config.run.tasks)} clients pretrain, {len(tasks)} task(s) train TD3 "
        f"(`rl.tasks`), methods {', '.join(config.run.methods)}, {config.rl.seeds} seed(s) x {config.rl.total_steps} "
        f"TD3 steps, {config.federation.rounds} federated rounds x {config.representation.local_epochs} local "
        f"epochs, {len(pretrain_seeds(config))} pretraining seed(s) per method. RL results for {len(data.curves)} of "
        f"{len(config.run.methods) * len(tasks)} (method, task) pairs.")
    overview.text("Completed stages: " + (", ".join(f"`{d}`" for d in data.done) if data.done else "none yet") + ".")
    # results first (the run, Table 2 and the paper's beside it), then what differs from the paper, then the rest
    return [overview, _table2_section(config, data), _paper_section(config, data), _deviations_section(config),
            _aggregate_section(config, data), _fig4_section(config, layout), _fig5_section(layout, data),
            _representation_section(config, data), _health_section(layout), _losses_section(data), _cost_section(data),
            *_closing_sections(config, layout)]


def _cost_section(data: ReportData) -> Section:
    """Wall and CPU time per stage, the load average at its end and the machine (``stages/*.json``)."""
    section = Section("Cost")
    if not data.timing:
        return section.text("No stage has recorded its time yet.")
    timing, cost = data.timing, data.cost
    order = sorted(timing, key=lambda k: (_STAGE_ORDER.index(k.split("/")[0]) if k.split("/")[0] in _STAGE_ORDER
                                          else len(_STAGE_ORDER), k))
    rows = []
    for k in order:
        c = cost.get(k, {})
        cpu, load = c.get("cpu_s"), c.get("load_1min")
        rows.append([k, f"{timing[k]:.1f}", "–" if cpu is None else f"{cpu:.1f}",
                     "–" if load is None else f"{load:.1f}", str(c.get("machine", "–"))])
    cpus = [cost[k]["cpu_s"] for k in order if "cpu_s" in cost.get(k, {})]
    rows.append(["total", f"{sum(timing.values()):.1f}", f"{sum(cpus):.1f}" if cpus else "–", "", ""])
    section.table((["Stage", "Wall (s)", "CPU (s)", "Load (1 min, at its end)", "Machine"], rows))
    return section.text(
        "Wall time accumulates over every invocation that did work (a resumed stage adds its parts); `report` is "
        "the last report's own time. Methods that train side by side (`rl.parallel_methods`) overlap, so the total "
        "wall time is more than the run took. CPU time: the stage's process (all threads) and its finished worker "
        "processes; on a shared machine it is the better measure of the work, and a load above the number of "
        "cores means other processes competed for them.")


def _deviations_section(config: Config) -> Section:
    """What this run does that the paper does not say, generated from the config (``fdrl.config.deviations``)."""
    d = deviations(config)
    section = Section("Deviations from the paper").text(
        "Generated from the config's sources (`fdrl.config.deviations`), not by hand. Keys with effect "
        "execution, rounding or report never change results: listed, they are not deviations of the method.")
    if d.differs:
        section.text(f"Values that differ from the paper's ({len(d.method_differs)} of the method):")
        section.table(tables.deviation_cells(d.differs, with_paper=True))
    else:
        section.text("Values that differ from the paper's: none; every value the paper states is in force.")
    return section.collapsed(f"Values the paper leaves open ({len(d.open)} keys; source: ours = our choice, reason in "
                             "docs/hyperparameters.md; literature = the cited work; inferred = implied by the "
                             "paper's numbers)", tables.deviation_cells(d.open, with_paper=False))


def _table2_section(config: Config, data: ReportData) -> Section:
    rcfg, rows = config.report, data.stability_rows
    n_sat = len({r["task"] for r in rows if r["saturated"]})
    n_none = len({r["task"] for r in rows if r["no_success"]})
    windows = sorted({(r["window"], r["checkpoints"]) for r in rows})
    window_text = ", ".join(f"{w} of {n}" for w, n in windows) or "none yet"
    table2 = Section("Table 2 analogue: stability over the first "
                     f"{rcfg.stability_window:.0%} of checkpoints (every downstream task)")
    table2.text(
        f"Window: the first {window_text} checkpoints. Final success: seed mean at the last checkpoint. "
        f"Mean seed std: std across seeds (ddof={rcfg.std_ddof}) at each checkpoint, averaged over the window. "
        "AUC of std: the sum of those "
        "per-checkpoint stds over the window (the paper's Table 2 'AUC Std', 28 x mean seed std at 40 checkpoints). "
        "Std of AUC: std across seeds of each seed's area (sum of success over the window), the paper's text "
        "definition. In parentheses: F-DRL's relative change against FedAvg on the same task (negative = more "
        f"stable). Tasks where every method reached {rcfg.saturation_threshold:.0f}% within the first quarter of "
        f"checkpoints are marked saturated ({n_sat} here): the paper omits those, variance is not informative; "
        f"so is it where no method succeeded at any checkpoint (marked no success, {n_none} here).")
    if len({r["task"] for r in rows}) > tables.WIDE_TABLE_TASKS:
        table2.text("One row per task here (final success / mean seed std per method); every metric of every "
                    "(task, method) is in `tables/stability.md`.")
    table2.table(tables.table2_cells(rows) if rows else (["Status"], [["no RL results yet"]]))
    noise = tables.noise_cells(rows)
    table2.text(tables.noise_note(rcfg.bootstrap_samples, config.run.seed))
    table2.table(noise if noise[1] else (["Status"], [["no task has both F-DRL and FedAvg results yet"]]))
    table2.text("CSV: `tables/stability.csv` (intervals in the `*_low`/`*_high` columns of the F-DRL rows).")
    return table2


def _paper_section(config: Config, data: ReportData, paper_table: Path = PAPER_TABLE) -> Section:
    """Table 2 ours beside the paper's (``fdrl.evaluation.paper``), as the study's README has it, with this run's
    budget beside the paper's (a smaller run is not expected to match) and the cells that differ."""
    section = Section("Table 2: ours beside the paper's")
    try:
        paper = read_paper_table(paper_table)
    except DataError as exc:
        return section.text(f"No comparison: {exc}.")
    rl, tasks = config.rl, downstream_tasks(config)
    in_paper = sorted({t for t, _ in paper})
    section.text(
        f"The paper's numbers (`results/paper/table2.csv`) come from 3 seeds x 200000 TD3 steps, 500-step episodes, "
        f"one evaluation of 10 episodes every 5000 steps; this run has {rl.seeds} seed(s) x {rl.total_steps} steps, "
        f"{config.run.episode_steps}-step episodes, {rl.eval_episodes} episode(s) every {rl.eval_every} steps. "
        "Where it is smaller (see the deviations below) its numbers are not expected to match. " + CELL_NOTE)
    if not any(t in in_paper for t in tasks):
        return section.text(f"None of this run's downstream tasks ({', '.join(tasks)}) is in the paper's Table 2 "
                            f"({', '.join(in_paper)}): add one to `rl.tasks` to compare.")
    body, differences = comparison(config.run.methods, tasks, data.stability_rows, paper)
    section.table((HEADER, body))
    section.text(tolerance_text() + (" Cells that differ here:" if differences else " No cell differs."))
    if differences:
        section.table((["Cell", "Difference"], [[cell, text] for cell, text in differences]))
    return section.text("The study (`fdrl study --preset table2`, `results/table2/README.md`) runs the paper's "
                        "protocol and explains each of its differences.")


def _aggregate_section(config: Config, data: ReportData) -> Section:
    section = Section("Across tasks: interquartile mean with stratified-bootstrap 95% CIs (rliable)").text(
        "IQM (25% trimmed mean) and mean of the final success over all (seed, task) runs, with percentile "
        f"intervals from {config.report.bootstrap_samples} stratified bootstrap resamples of the seeds within each "
        "task (Agarwal et al. 2021). The paper does not report this; with few seeds the intervals are wide.")
    return section.table(tables.aggregate_cells(data.aggregate_rows) if data.aggregate_rows
                         else (["Status"], [["not enough RL results yet"]]))


def _fig4_section(config: Config, layout: RunLayout) -> Section:
    return Section("Fig. 4 analogue: learning curves").image(
        layout.report / "figures" / "learning_curves.png",
        f"Success rate vs environment steps per downstream task: seed mean, shaded 95% CI "
        f"({config.report.ci_method}).")


def _fig5_section(layout: RunLayout, data: ReportData) -> Section:
    fig5 = Section("Fig. 5 analogue: aggregation weights")
    fig5.text("One row per pretraining seed. Rows: clients sorted by mean weight; columns: rounds, each normalised "
              "to sum 1 (section 4.5). Right: effective number of clients 1/Σw² (N = uniform averaging, 1 = one "
              "client takes all) and the spread max−min of the similarity scores sim_i (eq 11).")
    if data.weight_rows:
        fig5.table(tables.weights_cells(data.weight_rows))
    return fig5.image(layout.report / "figures" / "aggregation_weights.png",
                      "Aggregation weights W per round for F-DRL and FedAvg, per pretraining seed.")


def _representation_section(config: Config, data: ReportData) -> Section:
    section = Section("Representation: held-out F_phi diagnostics")
    section.text("Per round and client, on the client's held-out episodes: the MSE of F_phi's prediction of "
                 "z(s') (eq 6) over that of the trivial predictor z(s') ~ z(s) (below 1 = F_phi predicts better "
                 "than not moving), and the wrong-action accuracy: how often the true action's prediction is closer "
                 "(cosine) to z(s') than that of a permuted action (eq 7; 0.5 = chance; a float32 tie of the two "
                 "cosines counts as a miss, so large latents push it below 0.5). The paper reports neither.")
    for method, path in data.diagnostic_figures:
        section.image(path, f"{tables.label(method)}: held-out F_phi diagnostics per client over rounds, one row per "
                      "pretraining seed (dotted: trivial predictor, chance).")
    if data.diagnostic_rows:
        section.text("Last logged round (CSV: `tables/diagnostics.csv`):")
        section.table(tables.diagnostics_cells(data.diagnostic_rows))
    else:
        section.text("No per-round diagnostics logged yet.")
    epochs = config.representation.final_dynamics_epochs
    section.text(f"Final F_phi fit (`representation.final_dynamics_epochs` = {epochs}; the paper has none): after "
                 "the last round each client's F_phi is fitted to its frozen exported encoder, which it never met "
                 "in training. Held-out diagnostics before and after (CSV: `tables/final_fit.csv`):")
    section.table(tables.final_fit_cells(data.fit_rows) if data.fit_rows
                  else (["Status"], [["no final-fit records (final_fit.json) yet"]]))
    return section


def _health_section(layout: RunLayout) -> Section:
    """``fdrl diagnose``'s verdict summary, read from ``RUN_DIR/diagnose/diagnose_summary.csv``."""
    section = Section("Representation health (`fdrl diagnose`)")
    path = layout.diagnose / DIAGNOSE_FILES[0]
    if not path.is_file():
        return section.text(f"Not diagnosed yet: `fdrl diagnose {layout.root}` writes `diagnose/` after pretraining "
                            "(`fdrl run` does it on its own).")
    rows = read_csv(path, DIAGNOSE_COLUMNS, f"; rerun `fdrl diagnose {layout.root}`")
    section.text("Per (method, seed, client) on held-out data: input scale against the state's, within-task spread, "
                 "F_phi against the trivial predictor, the wrong-action loss against its chance value and its ties; "
                 "per (method, seed): how different the clients' exported encoders are and the effective clients "
                 "per round. Full tables and the thresholds' reasons: `diagnose/diagnose.md`.")
    return section.table((["Method", "Check", "Unhealthy", "Verdicts (count)", "Example (first unhealthy)",
                           "Threshold"], [[tables.label(r["method"]), r["check"], f"{r['unhealthy']} of {r['of']}",
                                           r["verdicts"], r["example"], r["threshold"]] for r in rows]))


def _losses_section(data: ReportData) -> Section:
    losses = Section("Pretraining losses per client")
    for r, path in data.loss_figures:
        losses.image(path, f"{plots.rounds_title(r)}: each loss term per client over rounds.")
    if not data.loss_figures:
        losses.text("No pretraining round logs yet.")
    return losses


def _closing_sections(config: Config, layout: RunLayout) -> list[Section]:
    live = Section("Live view").text(f"`tensorboard --logdir {layout.root}` shows the TensorBoard event files in "
                                     f"`{layout.tensorboard}` while a run goes.")
    versions = Section("Versions").table((["Package", "Version"], [[k, v] for k, v in package_versions().items()]))
    return [live, versions, Section("Config").code(to_toml(config))]


def render_markdown(sections: list[Section], base: Path) -> str:
    lines = ["# F-DRL run report", ""]
    for s in sections:
        lines += [f"## {s.title}", ""]
        for kind, value in s.blocks:
            if kind == "text":
                lines += [value, ""]
            elif kind == "table":
                lines += [tables.markdown_table(value)]
            elif kind == "image":
                path, caption = value
                lines += [f"![{caption}]({path.relative_to(base).as_posix()})", "", f"*{caption}*", ""]
            elif kind == "code":
                lines += ["```toml", value.rstrip(), "```", ""]
            elif kind == "details":
                summary, cells = value
                lines += [f"<details><summary>{html.escape(summary)}</summary>", "", tables.markdown_table(cells),
                          "</details>", ""]
    return "\n".join(lines)


_CSS = ("body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}"
        "table{border-collapse:collapse;margin:0.8em 0;font-size:0.9em}th,td{border:1px solid #ccc;"
        "padding:3px 8px;text-align:left}th{background:#f2f2f2}img{max-width:100%}pre{background:#f6f6f6;"
        "padding:0.8em;overflow:auto;font-size:0.85em}figcaption{font-style:italic;font-size:0.9em}")


def _inline(text: str) -> str:
    """Escape and turn `code` spans into <code>."""
    parts = html.escape(text).split("`")
    return "".join(f"<code>{p}</code>" if i % 2 else p for i, p in enumerate(parts))


def _html_table(cells: tables.Cells) -> list[str]:
    header, body = cells
    return ["<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr>",
            *["<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in body], "</table>"]


def render_html(sections: list[Section]) -> str:
    """One self-contained HTML page: figures embedded as base64 PNG."""
    out = ["<!doctype html><html><head><meta charset='utf-8'><title>F-DRL run report</title>",
           f"<style>{_CSS}</style></head><body><h1>F-DRL run report</h1>"]
    for s in sections:
        out.append(f"<h2>{html.escape(s.title)}</h2>")
        for kind, value in s.blocks:
            if kind == "text":
                out.append(f"<p>{_inline(value)}</p>")
            elif kind == "table":
                out += _html_table(value)
            elif kind == "details":
                summary, cells = value
                out += [f"<details><summary>{_inline(summary)}</summary>", *_html_table(cells), "</details>"]
            elif kind == "image":
                path, caption = value
                data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
                out.append(f"<figure><img alt='{html.escape(caption)}' src='data:image/png;base64,{data}'>"
                           f"<figcaption>{html.escape(caption)}</figcaption></figure>")
            elif kind == "code":
                out.append(f"<pre>{html.escape(value)}</pre>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"
