"""A study's README (``RESULTS/README.md``), regenerated from the committed results tree alone.

Table 2 with our numbers beside the paper's (``results/paper/table2.csv``), the chunk table (status, wall and
CPU hours, machine, commit), the total cost, the Fig. 4 and Fig. 5 analogues (figures under ``RESULTS/figures/``,
drawn by ``fdrl.evaluation.plots``) and "what differs from the paper and why": every differing cell starts as
*unexplained*; people explain it in ``RESULTS/explanations.md`` (a line ``- `<cell id>`: why``), which the README
includes and this module never writes. The README holds no time of its own generation: the same committed
files give the same bytes (a test regenerates it exactly).
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

from fdrl.chunks import chunk_config_path, plan, protocol_differences
from fdrl.config import PRETRAIN_METHODS, Config, deviations, downstream_tasks, load_config
from fdrl.evaluation import plots, tables
from fdrl.evaluation.paper import (
    CELL_NOTE,
    HEADER,
    PAPER_TABLE,
    comparison,
    number,
    read_paper_table,
    tolerance_text,
)
from fdrl.evaluation.report import WEIGHT_METHODS
from fdrl.evaluation.results import load_curves, load_final_fit, load_rounds
from fdrl.io import read_json, write_text
from fdrl.layout import open_run_dir, pretrain_seeds


def explained_ids(text: str) -> set[str]:
    """Cell ids that ``explanations.md`` explains: every ``- `<id>`...`` list item."""
    return set(re.findall(r"^\s*[-*]\s+`([^`]+)`", text, flags=re.MULTILINE))


def committed_status(config: Config, root: Path, chunk, manifest: dict, study_sha256: str) -> str:
    """``committed`` when the chunk ran the committed study config: the same bytes, or (its resolved config
    committed beside its manifest) the same ``effect = result`` keys; else which keys differ."""
    if manifest.get("study_config_sha256") == study_sha256:
        return "committed"
    ran_with = chunk_config_path(root, chunk)
    if not ran_with.is_file():
        return "committed, **other study config** (rerun it)"
    differing = protocol_differences(config, chunk, load_config(file=ran_with))
    if differing:
        return f"committed, **other study config**: {', '.join(differing)} (rerun it)"
    return "committed"


def _chunk_rows(config: Config, root: Path, chunks, manifests, study_sha256: str
                ) -> tuple[list[list[str]], float, float]:
    body, wall, cpu = [], 0.0, 0.0
    for chunk in chunks:
        m = manifests.get(chunk.id)
        if m is None:
            body.append([f"`{chunk.id}`", "to run", ", ".join(chunk.depends) or "–", "", "", "", "", ""])
            continue
        status = committed_status(config, root, chunk, m, study_sha256)
        wall += float(m.get("wall_s", 0.0))
        cpu += float(m.get("cpu_s", 0.0))
        mach = m.get("machine") or {}
        machine = f"{mach.get('usable_cores', '?')}/{mach.get('cpu_count', '?')} cores, {mach.get('cpu', '?')}"
        machine += f", {m.get('device', '?')}"
        git = m.get("git") or {}
        commit = (git.get("commit") or "no git")[:10] + (" (dirty)" if git.get("dirty") else "")
        attempts = int(m.get("attempts", 1))
        body.append([f"`{chunk.id}`", status + (f" ({attempts} attempts)" if attempts > 1 else ""),
                     ", ".join(chunk.depends) or "–", number(m.get("wall_s", 0.0) / 3600),
                     number(m.get("cpu_s", 0.0) / 3600),
                     machine, f"`{commit}`", str(m.get("finished_utc", ""))])
    return body, wall, cpu


def _versions(manifests: dict[str, dict]) -> list[list[str]]:
    values: dict[str, set[str]] = {}
    for m in manifests.values():
        for name, version in (m.get("versions") or {}).items():
            values.setdefault(name, set()).add(str(version))
    return [[name, " / ".join(sorted(v))] for name, v in sorted(values.items())]


def study_readme(results: Path, paper_table: Path = PAPER_TABLE) -> str:
    """The README text of the study in ``results`` (writes its figures under ``results/figures/``)."""
    config, layout = open_run_dir(Path(results))
    root = layout.root
    chunks = plan(config)
    manifests = {c.id: read_json(p) for c in chunks if (p := root / "chunks" / f"{c.id}.json").is_file()}
    tasks, methods, rcfg = downstream_tasks(config), config.run.methods, config.report
    curves = load_curves(layout, methods, tasks)
    rows = tables.stability_table(curves, methods, tasks, rcfg, seed=config.run.seed)
    paper = read_paper_table(paper_table)
    comparison_body, differences = comparison(methods, tasks, rows, paper)
    study_sha256 = hashlib.sha256(layout.config.read_bytes()).hexdigest()  # the committed bytes, not re-rendered
    chunk_body, wall, cpu = _chunk_rows(config, root, chunks, manifests, study_sha256)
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
        "## Table 2: ours / the paper's", "", CELL_NOTE, "",
    ]
    lines += [tables.markdown_table((HEADER, comparison_body)) if comparison_body else "No results yet.", ""]
    noise = tables.noise_cells(rows)
    lines += ["### F-DRL against FedAvg: beyond seed noise?", "", tables.noise_note(rcfg.bootstrap_samples,
                                                                                  config.run.seed), ""]
    lines += [tables.markdown_table(noise) if noise[1] else "No task has both F-DRL and FedAvg results yet.", ""]

    lines += ["## What differs from the paper and why", ""]
    lines += [tolerance_text() + " Each difference is *unexplained* until `explanations.md` has a line "
              "``- `<id>`: why``.", ""]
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
                  "chance; a float32 tie of the two cosines counts as a miss, so large latents push it below 0.5: "
                  "`fdrl diagnose` counts the ties), for the exported pair before and after the "
                  "final F_phi fit (`representation.final_dynamics_epochs`).", "",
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

