"""Figures (matplotlib, Agg): Fig. 4 learning curves, Fig. 5 weight heat map, pretraining losses, held-out
F_phi diagnostics.

Each function returns a ``Figure``; ``save_png`` writes it atomically. Every method has one colour in
every figure (``METHOD_COLORS``).
"""

from __future__ import annotations

import functools
import math
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from fdrl.evaluation.metrics import effective_clients_per_round, mean_ci, similarity_spread, weight_matrix
from fdrl.evaluation.results import Curves, Rounds
from fdrl.evaluation.tables import label
from fdrl.io import atomic_path

if TYPE_CHECKING:
    from matplotlib.figure import Figure


@functools.cache
def pyplot() -> ModuleType:
    """matplotlib's pyplot on the Agg backend, imported on the first figure: every worker process imports this
    module through the pipeline, and matplotlib would add most of a second to each one's start."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot

    return matplotlib.pyplot


def _integer_ticks(axis) -> None:
    axis.set_major_locator(pyplot().MaxNLocator(integer=True))

METHOD_COLORS = {"fdrl": "#d62728", "fedavg": "#1f77b4", "centralized": "#2ca02c", "local": "#ff7f0e",
                 "raw": "#7f7f7f"}
"""One colour per method across all figures (ours in red, as the paper's Fig. 4)."""


def color(method: str) -> str:
    return METHOD_COLORS.get(method, "#9467bd")


def save_png(fig: Figure, path: Path, dpi: int = 110) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi, bbox_inches="tight")
    pyplot().close(fig)


def _grid(n: int, ncols: int) -> tuple[int, int]:
    ncols = max(1, min(ncols, n))
    return math.ceil(n / ncols), ncols


def panel_letter(index: int) -> str:
    """Panel labels a, b, ..., z, aa, ab, ... (MT50 has 50 panels)."""
    letters = ""
    index += 1
    while index:
        index, rest = divmod(index - 1, 26)
        letters = chr(ord("a") + rest) + letters
    return letters


def client_colors(n: int) -> list:
    """``n`` distinguishable line colours: tab10 up to 10 clients, tab20 up to 20, then evenly spaced on turbo."""
    if n <= 20:
        palette = pyplot().get_cmap("tab10" if n <= 10 else "tab20")
        return [palette(i) for i in range(n)]
    return [pyplot().get_cmap("turbo")(x) for x in np.linspace(0.03, 0.97, n)]


def _legend_columns(n: int) -> int:
    """Columns of a figure legend of ``n`` clients: 4 up to 8 entries, then enough for at most ~8 rows."""
    return 4 if n <= 8 else min(8, math.ceil(n / 8))


ARM_PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22",
               "#17becf")
"""tab10: the colours of a study's arms that are not named after a method."""


def arm_colors(arms: list[str]) -> dict[str, str]:
    """One colour per arm, the same in every figure of a study: an arm named after a method keeps the method's
    colour (``METHOD_COLORS``); the others take tab10's colours in arm order, skipping those already taken."""
    taken = {a: METHOD_COLORS[a] for a in arms if a in METHOD_COLORS}
    free = iter([c for c in ARM_PALETTE if c not in taken.values()] + list(client_colors(20)))
    return {a: taken[a] if a in taken else next(free) for a in arms}


def curve_band(curves: Curves, ci_method: str = "t", bootstrap_samples: int = 2000
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What a Fig. 4 line shows: the mean success over seeds per checkpoint and its 95% CI (``metrics.mean_ci``:
    ``t``, mean +- t_{0.975, n-1} s / sqrt(n), or ``bootstrap``); NaN bounds with one seed."""
    return mean_ci(curves.success, ci_method, bootstrap_samples=bootstrap_samples)


CURVE_COLUMNS = ("method", "task", "step", "seeds", "mean_success", "ci_low", "ci_high")


def curve_rows(curves: dict[tuple[str, str], Curves], methods: list[str], tasks: list[str], ci_method: str = "t",
               bootstrap_samples: int = 2000) -> list[dict]:
    """The numbers behind ``learning_curves`` (``CURVE_COLUMNS``), one row per (method, task, checkpoint), the CI
    unclipped (the figure clips its band to 0-100)."""
    rows = []
    for method in methods:
        for task in tasks:
            c = curves.get((method, task))
            if c is None:
                continue
            mean, low, high = curve_band(c, ci_method, bootstrap_samples)
            rows += [{"method": method, "task": task, "step": int(step), "seeds": len(c.seeds),
                      "mean_success": float(m), "ci_low": float(lo), "ci_high": float(hi)}
                     for step, m, lo, hi in zip(c.steps, mean, low, high, strict=True)]
    return rows


def learning_curves(curves: dict[tuple[str, str], Curves], methods: list[str], tasks: list[str],
                    ci_method: str = "t", bootstrap_samples: int = 2000, labels: dict[str, str] | None = None,
                    colors: dict[str, str] | None = None) -> Figure:
    """Fig. 4 analogue: one panel per task, success (%) vs environment steps, seed mean and 95% CI band
    (``curve_band``), one line per method (or study arm). ``labels``/``colors``: the legend's text and the line
    colour per method (default ``tables.label`` and ``color``; a study passes its arms', with seed counts)."""
    labels, colors = labels or {}, colors or {}
    shown = [t for t in tasks if any((m, t) in curves for m in methods)] or list(tasks)
    many = len(shown) > 16  # MT50-sized: small multiples, five to a row
    nrows, ncols = _grid(len(shown), 5 if many else 4)
    fig, axes = pyplot().subplots(nrows, ncols, figsize=((3.0, 2.4) if many else (3.6, 2.9)) * np.array([ncols, nrows]),
                                  squeeze=False, sharey=True)
    handles = {}
    for ax, (letter, task) in zip(axes.flat, ((panel_letter(i), t) for i, t in enumerate(shown)), strict=False):
        for method in methods:
            c = curves.get((method, task))
            if c is None:
                continue
            mean, low, high = curve_band(c, ci_method, bootstrap_samples)
            ours = method == "fdrl"  # drawn on top: overlapping curves (e.g. all at 0%) must not hide it
            tint = colors.get(method, color(method))
            handles.setdefault(method, ax.plot(
                c.steps, mean, color=tint, lw=2.0 if ours else 1.4, zorder=4 if ours else 3,
                marker="o" if c.steps.size < 12 else None, ms=3, label=f"{method} (n={len(c.seeds)})")[0])
            if np.all(np.isfinite(low)):
                ax.fill_between(c.steps, np.clip(low, 0, 100), np.clip(high, 0, 100), color=tint,
                                alpha=0.15, lw=0, zorder=1)
        ax.set_title(f"({letter}) {task}", fontsize=9)
        ax.set_ylim(-3, 103)
        ax.grid(alpha=0.3)
        ax.set_xlabel("environment steps", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.xaxis.get_offset_text().set_fontsize(7)
    for ax in axes[:, 0]:
        ax.set_ylabel("success rate (%)", fontsize=8)
    for ax in list(axes.flat)[len(shown):]:
        ax.axis("off")
    if handles:
        names = [labels.get(m, label(m)) for m in handles]
        ncol = len(names) if len(names) <= 5 else 3  # a study's six arms with seed counts: two rows of three
        fig.legend(list(handles.values()), names, loc="lower center", ncol=ncol, fontsize=8, frameon=False,
                   bbox_to_anchor=(0.5, -0.02 - 0.05 * (math.ceil(len(names) / ncol) - 1)))
    fig.suptitle(f"Downstream TD3 success (mean over seeds, 95% CI: {ci_method})", fontsize=10)
    fig.tight_layout(rect=(0, 0.04, 1, 0.97))
    return fig


def aggregate_figure(iqm: dict, profiles: dict, labels: dict[str, str] | None = None,
                     colors: dict[str, str] | None = None) -> Figure:
    """rliable's two plots across tasks (Agarwal et al. 2021): left, each arm's IQM of its per-seed AUCs with the
    stratified-bootstrap 95% CI (``metrics.Aggregate``); right, its performance profile, the fraction of (seed,
    task) AUCs above each threshold with its band (``statistics.Profile``)."""
    labels, colors = labels or {}, colors or {}
    arms = list(iqm)
    fig, (ax_i, ax_p) = pyplot().subplots(1, 2, figsize=(11, max(2.6, 0.45 * len(arms) + 1.4)),
                                          gridspec_kw={"width_ratios": [2, 3]})
    for y, arm in enumerate(arms):
        a = iqm[arm]
        tint = colors.get(arm, color(arm))
        ax_i.plot([a.iqm_low, a.iqm_high], [y, y], color=tint, lw=6, alpha=0.45, solid_capstyle="butt")
        ax_i.plot([a.iqm], [y], marker="|", ms=14, mew=2, color="k")
        p = profiles.get(arm)
        if p is not None:
            ax_p.plot(p.taus, p.fraction, color=tint, lw=1.6, label=labels.get(arm, arm))
            ax_p.fill_between(p.taus, p.low, p.high, color=tint, alpha=0.15, lw=0)
    ax_i.set_yticks(range(len(arms)), [labels.get(a, a) for a in arms], fontsize=7)
    ax_i.invert_yaxis()
    ax_i.set_xlim(-2, 102)
    ax_i.set_xlabel("IQM of per-seed AUC (% success), 95% CI", fontsize=8)
    ax_i.grid(axis="x", alpha=0.3)
    ax_p.set_xlim(0, 100)
    ax_p.set_ylim(-0.02, 1.02)
    ax_p.set_xlabel("per-seed AUC threshold τ (% success)", fontsize=8)
    ax_p.set_ylabel("fraction of (seed, task) runs with AUC > τ", fontsize=8)
    ax_p.grid(alpha=0.3)
    if arms:
        ax_p.legend(fontsize=7, loc="best", framealpha=0.85)
    for ax in (ax_i, ax_p):
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    return fig


def rounds_title(rounds: Rounds) -> str:
    """``F-DRL (ours), seed k``: one pretraining seed of one method."""
    return f"{label(rounds.method)}, seed {rounds.seed}"


def weight_heatmap(rounds: list[Rounds]) -> Figure:
    """Fig. 5 analogue: W (rows = clients sorted by mean weight, columns = rounds, each round sums to 1) per
    method and pretraining seed, beside the effective number of clients 1/sum(w^2) and the spread of sim_i per round."""
    rounds = [r for r in rounds if r.weights is not None]
    clients = max((len(r.clients) for r in rounds), default=7)
    row_height = max(2.9, 0.16 * clients + 1.2) if len(rounds) > 1 else max(0.45 * 7, 0.16 * clients) + 1.6
    label_size = 7 if clients <= 20 else 5
    fig, axes = pyplot().subplots(max(len(rounds), 1), 2, figsize=(11, row_height * max(len(rounds), 1)), squeeze=False,
                                  gridspec_kw={"width_ratios": [3, 2]})
    if not rounds:
        axes[0, 0].text(0.5, 0.5, "no aggregation rounds logged yet", ha="center", va="center")
        for ax in axes.flat:
            ax.axis("off")
        return fig
    vmax = max(float(weight_matrix(r.weights, r.clients)[0].max()) for r in rounds)
    for (ax_w, ax_n), r in zip(axes, rounds, strict=True):
        W, rows = weight_matrix(r.weights, r.clients)
        n = len(r.clients)
        image = ax_w.imshow(W, aspect="auto", cmap="viridis", vmin=0.0, vmax=vmax, interpolation="nearest",
                            extent=(r.rounds[0] - 0.5, r.rounds[-1] + 0.5, n - 0.5, -0.5))
        ax_w.set_yticks(range(n), rows, fontsize=label_size)
        if len(r.rounds) <= 12 and n <= 12:  # few cells: print each weight, so near-uniform rounds are readable too
            for i in range(n):
                for j, round_number in enumerate(r.rounds):
                    ax_w.text(round_number, i, f"{W[i, j]:.2f}", ha="center", va="center", fontsize=6,
                              color="white" if W[i, j] < 0.6 * vmax else "black")
        ax_w.set_xlabel("federated round", fontsize=8)
        _integer_ticks(ax_w.xaxis)
        ax_w.set_title(f"{rounds_title(r)}: aggregation weights W (uniform = {1 / n:.3f})", fontsize=9)
        ax_w.tick_params(labelsize=7)
        fig.colorbar(image, ax=ax_w, fraction=0.04, pad=0.02).ax.tick_params(labelsize=7)
        ax_n.plot(r.rounds, effective_clients_per_round(r.weights), color=color(r.method), lw=1.6, marker="o",
                  ms=2.5, label="effective clients 1/Σw²")
        ax_n.axhline(n, color="k", lw=0.8, ls=":", label=f"N = {n} (uniform)")
        ax_n.set_ylim(0, n + 0.5)
        ax_n.set_xlabel("federated round", fontsize=8)
        _integer_ticks(ax_n.xaxis)
        ax_n.set_ylabel("effective clients", fontsize=8)
        ax_n.tick_params(labelsize=7)
        ax_n.grid(alpha=0.3)
        lines = ax_n.get_legend_handles_labels()
        if r.similarity is not None:
            twin = ax_n.twinx()
            twin.plot(r.rounds, similarity_spread(r.similarity), color="#555555", lw=1.2, ls="--",
                      label="sim spread max−min")
            twin.set_ylabel("similarity spread", fontsize=8)
            twin.tick_params(labelsize=7)
            more = twin.get_legend_handles_labels()
            lines = (lines[0] + more[0], lines[1] + more[1])
        ax_n.legend(*lines, fontsize=7, loc="best", framealpha=0.85)
    fig.tight_layout()
    return fig


def pretraining_losses(rounds: Rounds) -> Figure:
    """Each loss term of one pretraining method, one line per client, over federated rounds (mean over the
    round's local epochs). Log scale where a term is positive and spans over a decade (the terms differ by orders)."""
    terms = sorted({t for per_client in rounds.losses.values() for t in per_client})
    nrows, ncols = _grid(max(len(terms), 1), 4)
    fig, axes = pyplot().subplots(nrows, ncols, figsize=(3.4 * ncols, 2.6 * nrows), squeeze=False)
    clients = list(rounds.losses)
    palette = client_colors(len(clients))
    for ax, term in zip(axes.flat, terms, strict=False):
        values = []
        for i, client in enumerate(clients):
            y = rounds.losses[client].get(term)
            if y is None:
                continue
            ax.plot(rounds.rounds[: y.size], y, color=palette[i], lw=1.3 if len(clients) <= 10 else 0.9, label=client)
            values.append(y)
        finite = np.concatenate([v[np.isfinite(v)] for v in values]) if values else np.array([])
        if finite.size and finite.min() > 0 and finite.max() > 10 * finite.min():
            ax.set_yscale("log")
            ax.yaxis.set_minor_formatter(pyplot().NullFormatter())
        _integer_ticks(ax.xaxis)
        ax.set_title(term, fontsize=9)
        ax.set_xlabel("federated round", fontsize=8)
        ax.tick_params(which="both", labelsize=7)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(terms):]:
        ax.axis("off")
    if not terms:
        axes[0, 0].text(0.5, 0.5, "no losses logged yet", ha="center", va="center")
    _client_legend(fig, axes[0, 0])
    fig.suptitle(f"{rounds_title(rounds)}: pretraining losses per client", fontsize=10)
    fig.tight_layout(rect=(0, 0.05, 1, 0.96))
    return fig


def _client_legend(fig: Figure, ax) -> None:
    """One legend of ``ax``'s client lines under the figure, in as many columns as ``_legend_columns`` says."""
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="upper center", ncol=_legend_columns(len(labels)), fontsize=7,
                   frameon=False, bbox_to_anchor=(0.5, 0.0))


DIAGNOSTIC_PANELS = (("val_mse_ratio", "held-out MSE of F_phi / trivial z(s') ~ z(s)", 1.0),
                     ("val_wrong_action_accuracy", "held-out wrong-action accuracy (eq 7)", 0.5))
"""The diagnostics drawn per round: key, title and the reference line (trivial predictor; chance)."""


def representation_diagnostics(rounds: list[Rounds]) -> Figure:
    """F_phi's held-out diagnostics per client over rounds: one row per pretraining seed of one method, one column
    per diagnostic, the dotted line at the trivial predictor (ratio 1) and at chance (accuracy 0.5)."""
    rounds = [r for r in rounds if r.diagnostics] or rounds[:1]
    fig, axes = pyplot().subplots(max(len(rounds), 1), len(DIAGNOSTIC_PANELS), figsize=(10, 2.8 * max(len(rounds), 1)),
                                  squeeze=False)
    for row, r in zip(axes, rounds, strict=False):
        palette = client_colors(len(r.diagnostics))
        for ax, (key, title, reference) in zip(row, DIAGNOSTIC_PANELS, strict=True):
            for i, (client, values) in enumerate(r.diagnostics.items()):
                if key in values:
                    ax.plot(r.rounds, values[key], color=palette[i], lw=1.3, marker="o" if len(r.rounds) < 12
                            else None, ms=2.5, label=client)
            ax.axhline(reference, color="k", lw=0.8, ls=":")
            ax.set_title(f"{rounds_title(r)}: {title}", fontsize=8)
            ax.set_xlabel("federated round", fontsize=8)
            _integer_ticks(ax.xaxis)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
    if not any(r.diagnostics for r in rounds):
        axes[0, 0].text(0.5, 0.5, "no diagnostics logged yet", ha="center", va="center", transform=axes[0, 0].transAxes)
    _client_legend(fig, axes[0, 0])
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    return fig
