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
from importlib import metadata
from pathlib import Path

from fdrl.config import PRETRAIN_METHODS, Config, to_toml
from fdrl.evaluation import plots, tables
from fdrl.evaluation.results import load_curves, load_rounds
from fdrl.io import read_json, write_json, write_text
from fdrl.layout import RunLayout
from fdrl.progress import NULL_PROGRESS, Progress

PACKAGES = ("fdrl", "torch", "numpy", "metaworld", "mujoco", "gymnasium", "minari", "flwr", "ray", "rliable",
            "matplotlib", "safetensors")
_STAGE_ORDER = ("collect", "pretrain", "train", "report")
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


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version(), "platform": platform.platform()}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def stage_status(layout: RunLayout) -> tuple[list[str], dict[str, float]]:
    """Completed stage markers and the wall time per stage (``stages/timing.json``)."""
    stages = layout.root / "stages"
    done = sorted(p.stem for p in stages.glob("*.done") if p.stem != "report") if stages.is_dir() else []
    timing_path = stages / "timing.json"
    timing = read_json(timing_path) if timing_path.is_file() else {}
    return done, {str(k): float(v) for k, v in timing.items()}


def inputs_fingerprint(layout: RunLayout) -> str:
    """A hash of every file the report reads (name, size, mtime): it changes whenever a stage writes."""
    root = layout.root
    paths = [layout.config, *root.glob("rl/*/*/seed*/results.csv"), *root.glob("pretrain/*/rounds/round_*.json"),
             *(p for p in root.glob("stages/*.done") if p != layout.stage_marker("report"))]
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


def write_report(config: Config, layout: RunLayout, progress: Progress = NULL_PROGRESS) -> Path:
    """Build every table and figure from the run directory's files and write ``report/index.{md,html}``.

    Returns the path of ``index.html``. Sections without data say so instead of failing.
    """
    start = time.perf_counter()
    fingerprint = inputs_fingerprint(layout)  # before reading: a file written meanwhile makes the report stale
    out = layout.report
    figures, table_dir = out / "figures", out / "tables"
    methods, tasks, rcfg = config.run.methods, config.run.tasks, config.report
    progress.start("report", 5)

    curves = load_curves(layout, methods, tasks)
    stability_rows = tables.stability_table(curves, methods, tasks, rcfg)
    aggregate_rows = tables.aggregate_table(curves, methods, tasks, rcfg.bootstrap_samples, config.run.seed)
    write_text(table_dir / "stability.csv", tables.to_csv(stability_rows, tables.TABLE2_COLUMNS))
    write_text(table_dir / "stability.md", tables.markdown_table(tables.stability_cells(stability_rows)))
    write_text(table_dir / "aggregate.csv", tables.to_csv(aggregate_rows))
    write_text(table_dir / "aggregate.md", tables.markdown_table(tables.aggregate_cells(aggregate_rows)))
    progress.advance("report")

    plots.save_png(plots.learning_curves(curves, methods, tasks, rcfg.ci_method, rcfg.bootstrap_samples),
                   figures / "learning_curves.png")
    progress.advance("report")

    rounds = {m: load_rounds(layout, m) for m in PRETRAIN_METHODS if m in methods}
    weight_rounds = [rounds[m] for m in WEIGHT_METHODS if m in rounds and rounds[m].weights is not None]
    weight_rows = tables.weights_table([r for r in rounds.values() if r.weights is not None])
    write_text(table_dir / "aggregation.csv", tables.to_csv(weight_rows))
    write_text(table_dir / "aggregation.md", tables.markdown_table(tables.weights_cells(weight_rows)))
    plots.save_png(plots.weight_heatmap(weight_rounds), figures / "aggregation_weights.png")
    progress.advance("report")
    loss_figures = []
    for method, r in rounds.items():
        if r.losses:
            path = figures / f"pretraining_losses_{method}.png"
            plots.save_png(plots.pretraining_losses(r), path)
            loss_figures.append((method, path))
    progress.advance("report")

    done, timing = stage_status(layout)
    sections = _sections(config, layout, curves, stability_rows, aggregate_rows, weight_rows, weight_rounds,
                         loss_figures, done, timing)
    write_text(out / "index.md", render_markdown(sections, out))
    write_text(out / "index.html", render_html(sections))
    write_json(out / "summary.json", {"stability": stability_rows, "aggregate": aggregate_rows,
                                      "aggregation": weight_rows, "stages_done": done, "timing_s": timing,
                                      "report_s": time.perf_counter() - start})
    write_text(layout.stage_marker("report"), fingerprint + "\n")
    progress.advance("report")
    progress.info(f"report: {len(curves)} (method, task) curves, {len(weight_rounds)} weight logs -> {out}")
    return out / "index.html"


def _sections(config, layout, curves, stability_rows, aggregate_rows, weight_rows, weight_rounds, loss_figures,
              done, timing) -> list[Section]:
    rcfg = config.report
    figures = layout.report / "figures"
    expected = len(config.run.methods) * len(config.run.tasks)
    overview = Section("Run").text(
        f"Run directory `{layout.root}`: {len(config.run.tasks)} tasks, methods {', '.join(config.run.methods)}, "
        f"{config.rl.seeds} seed(s) x {config.rl.total_steps} TD3 steps, {config.federation.rounds} federated "
        f"rounds x {config.representation.local_epochs} local epochs. RL results for {len(curves)} of "
        f"{expected} (method, task) pairs.")
    overview.text("Completed stages: " + (", ".join(f"`{d}`" for d in done) if done else "none yet") + ".")
    if timing:
        order = sorted(timing, key=lambda k: (_STAGE_ORDER.index(k.split("/")[0]) if k.split("/")[0] in _STAGE_ORDER
                                              else len(_STAGE_ORDER), k))
        overview.table((["Stage", "Wall time (s)"],
                        [[k, f"{timing[k]:.1f}"] for k in order] + [["total", f"{sum(timing.values()):.1f}"]]))
        overview.text("Wall time accumulates over every invocation that did work (a resumed stage adds its parts); "
                      "`report` is the last report's own time.")

    n_sat = len({r["task"] for r in stability_rows if r["saturated"]})
    n_none = len({r["task"] for r in stability_rows if r["no_success"]})
    windows = sorted({(r["window"], r["checkpoints"]) for r in stability_rows})
    window_text = ", ".join(f"{w} of {n}" for w, n in windows) or "none yet"
    table2 = Section("Table 2 analogue: stability over the first "
                     f"{rcfg.stability_window:.0%} of checkpoints (every task)")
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
    table2.table(tables.stability_cells(stability_rows) if stability_rows else (["Status"], [["no RL results yet"]]))
    table2.text("CSV: `tables/stability.csv`.")

    aggregate = Section("Across tasks: interquartile mean with stratified-bootstrap 95% CIs (rliable)").text(
        "IQM (25% trimmed mean) and mean of the final success over all (seed, task) runs, with percentile "
        f"intervals from {rcfg.bootstrap_samples} stratified bootstrap resamples of the seeds within each task "
        "(Agarwal et al. 2021). The paper does not report this; with few seeds the intervals are wide.")
    aggregate.table(tables.aggregate_cells(aggregate_rows) if aggregate_rows
                    else (["Status"], [["not enough RL results yet"]]))

    fig4 = Section("Fig. 4 analogue: learning curves").image(
        figures / "learning_curves.png",
        f"Success rate vs environment steps per task: seed mean, shaded 95% CI ({rcfg.ci_method}).")

    fig5 = Section("Fig. 5 analogue: aggregation weights")
    fig5.text("Rows: clients sorted by mean weight; columns: rounds, each normalised to sum 1 (section 4.5). "
              "Right: effective number of clients 1/Σw² (N = uniform averaging, 1 = one client takes all) and "
              "the spread max−min of the similarity scores sim_i (eq 11).")
    if weight_rows:
        fig5.table(tables.weights_cells(weight_rows))
    fig5.image(figures / "aggregation_weights.png", "Aggregation weights W per round for F-DRL and FedAvg.")

    losses = Section("Pretraining losses per client")
    for method, path in loss_figures:
        losses.image(path, f"{tables.label(method)}: each loss term per client over rounds.")
    if not loss_figures:
        losses.text("No pretraining round logs yet.")

    live = Section("Live view").text(f"`tensorboard --logdir {layout.root}` shows the TensorBoard event files in "
                                     f"`{layout.tensorboard}` while a run goes.")
    versions = Section("Versions").table((["Package", "Version"], [[k, v] for k, v in package_versions().items()]))
    cfg = Section("Config").code(to_toml(config))
    return [overview, table2, aggregate, fig4, fig5, losses, live, versions, cfg]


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
    return "\n".join(lines)


_CSS = ("body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}"
        "table{border-collapse:collapse;margin:0.8em 0;font-size:0.9em}th,td{border:1px solid #ccc;"
        "padding:3px 8px;text-align:left}th{background:#f2f2f2}img{max-width:100%}pre{background:#f6f6f6;"
        "padding:0.8em;overflow:auto;font-size:0.85em}figcaption{font-style:italic;font-size:0.9em}")


def _inline(text: str) -> str:
    """Escape and turn `code` spans into <code>."""
    parts = html.escape(text).split("`")
    return "".join(f"<code>{p}</code>" if i % 2 else p for i, p in enumerate(parts))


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
                header, body = value
                out.append("<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr>")
                out += ["<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in body]
                out.append("</table>")
            elif kind == "image":
                path, caption = value
                data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
                out.append(f"<figure><img alt='{html.escape(caption)}' src='data:image/png;base64,{data}'>"
                           f"<figcaption>{html.escape(caption)}</figcaption></figure>")
            elif kind == "code":
                out.append(f"<pre>{html.escape(value)}</pre>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"
