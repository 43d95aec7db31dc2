"""A study's README (``RESULTS/README.md``), regenerated from the committed results tree alone.

Table 2 with our numbers beside the paper's (``results/paper/table2.csv``), the chunk table (status, wall and
CPU hours, machine, commit), the total cost, the Fig. 4 and Fig. 5 analogues (figures under ``RESULTS/figures/``,
drawn by ``fdrl.evaluation.plots``) and "what differs from the paper and why": every differing cell starts as
*unexplained*; people explain it in ``RESULTS/explanations.md`` (a line ``- `<cell id>`: why``), which the README
includes and this module never writes. The README holds no time of its own generation: the same committed
files give the same bytes (a test regenerates it exactly).

A study with arms (``study.toml``, ``fdrl.study_arms``) gets one row per arm (an arm with the paper's preset beside
the paper's row of its method), its questions answered side by side with two-sided permutation tests, bootstrap
intervals, rliable's IQM and performance profiles (``fdrl.evaluation.study_questions``), and the deviations of
each arm; a study without arms (results/table2) keeps its F-DRL-against-FedAvg interval section.
"""

from __future__ import annotations

import re
from pathlib import Path

from fdrl.chunks import chunk_config_path, plan, protocol_differences
from fdrl.config import PRETRAIN_METHODS, Config, deviations, downstream_tasks, load_config
from fdrl.evaluation import study_questions, study_sections, tables
from fdrl.evaluation.paper import (
    CELL_NOTE,
    HEADER,
    PAPER_TABLE,
    comparison,
    number,
    read_paper_table,
    tolerance_text,
)
from fdrl.evaluation.results import load_curves, load_final_fit
from fdrl.io import read_json, write_text
from fdrl.layout import open_run_dir, pretrain_seeds
from fdrl.study_arms import STUDY_FILE, Study, arm_config, read_study, study_sha256


def explained_ids(text: str) -> set[str]:
    """Cell ids that ``explanations.md`` explains: every ``- `<id>`...`` list item."""
    return set(re.findall(r"^\s*[-*]\s+`([^`]+)`", text, flags=re.MULTILINE))


def committed_status(config: Config | Study, root: Path, chunk, manifest: dict, sha256: str) -> str:
    """``committed`` when the chunk ran the committed study config: the same bytes, or (its resolved config
    committed beside its manifest) the same ``effect = result`` keys; else which keys differ."""
    if manifest.get("study_config_sha256") == sha256:
        return "committed"
    ran_with = chunk_config_path(root, chunk)
    if not ran_with.is_file():
        return "committed, **other study config** (rerun it)"
    differing = protocol_differences(config, chunk, load_config(file=ran_with))
    if differing:
        return f"committed, **other study config**: {', '.join(differing)} (rerun it)"
    return "committed"


def _chunk_rows(config: Config | Study, root: Path, chunks, manifests, sha256: str
                ) -> tuple[list[list[str]], float, float]:
    body, wall, cpu = [], 0.0, 0.0
    for chunk in chunks:
        m = manifests.get(chunk.id)
        if m is None:
            body.append([f"`{chunk.id}`", "to run", ", ".join(chunk.depends) or "–", "", "", "", "", ""])
            continue
        status = committed_status(config, root, chunk, m, sha256)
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
    study = read_study(root, config)
    chunks = plan(study)
    manifests = {c.id: read_json(p) for c in chunks if (p := root / "chunks" / f"{c.id}.json").is_file()}
    tasks, rcfg = downstream_tasks(config), config.report
    methods = [a.name for a in study.arms]  # (without arms: run.methods)
    curves = study_sections.committed_curves(load_curves(layout, methods, tasks),
                                             study_sections.committed_train_seeds(study, root))
    rows = tables.stability_table(curves, methods, tasks, rcfg, seed=config.run.seed)
    paper = _paper_rows(study, read_paper_table(paper_table))
    comparison_body, differences = comparison(methods, tasks, rows, paper)
    study_file = root / STUDY_FILE
    sha256 = study_sha256(layout.config.read_bytes(),  # the committed bytes, not re-rendered
                          study_file.read_bytes() if study.has_arms else None)
    chunk_body, wall, cpu = _chunk_rows(study, root, chunks, manifests, sha256)
    explanations_path = root / "explanations.md"
    explanations = explanations_path.read_text() if explanations_path.is_file() else ""
    explained = explained_ids(explanations)

    pretrained = [a.name for a in study.arms if a.method in PRETRAIN_METHODS]
    lines = [
        "# Table 2 reproduction study" if not study.has_arms else f"# Study {root.name}", "",
        "Generated by `fdrl report <this directory> --study` from the committed files of this directory only "
        "(and the paper's numbers in `results/paper/table2.csv`); do not edit it by hand: explanations go into "
        "`explanations.md`.", "",
        "## Protocol", "",
        f"Fixed before the run (`config.toml`{', `study.toml`' if study.has_arms else ''}, sha256 `{sha256[:16]}`): "
        f"{len(config.run.tasks)} clients ({', '.join(config.run.tasks)}) pretrain "
        f"{', '.join(pretrained) or 'nothing'} for {config.federation.rounds} rounds "
        f"x {config.representation.local_epochs} local epochs ("
        + ("one pretraining per RL seed" if config.federation.pretrain_per_seed else "one pretraining for all seeds")
        + f"); downstream TD3 on {', '.join(tasks)} for {', '.join(methods)}: {config.rl.seeds} seeds x "
        f"{config.rl.total_steps} steps, {config.rl.eval_episodes} evaluation episodes every "
        f"{config.rl.eval_every} steps; window {rcfg.stability_window:.0%} of the checkpoints, std ddof "
        f"{rcfg.std_ddof}.", "",
        "## Table 2: ours / the paper's", "", CELL_NOTE, "",
    ]
    lines += [tables.markdown_table((HEADER, comparison_body)) if comparison_body else "No results yet.", ""]
    if study.has_arms:
        lines += _arm_lines(study) + _question_lines(study, curves, tasks)
    else:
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
    names = None if study.has_arms else {m: tables.label(m) for m in methods}
    lines += study_sections.fig4_lines(curves, methods, tasks, config, figures, names)
    lines += study_sections.aggregate_lines(curves, methods, tasks, config, figures, names)
    lines += study_sections.fig5_lines(study, layout, manifests, figures)
    lines += study_sections.health_lines(study, root, manifests)

    seeds = pretrain_seeds(config)
    lines += ["## Representation diagnostics: F_phi against the trivial predictor", ""]
    fits = [f for m in pretrained for k in seeds if (f := load_final_fit(layout, m, k))]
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
    lines += ["Generated from the config sources (`fdrl.config.deviations`): the values in force that differ from "
              "the paper's, for every method.", ""]
    for arm in study.arms if study.has_arms else [None]:
        found = deviations(arm_config(study, arm) if arm is not None else config)
        lines += [f"### Arm `{arm.name}` ({arm.method}{', preset ' + arm.preset if arm.preset else ''})", ""] \
            if arm is not None else []
        lines += [tables.markdown_table(tables.deviation_cells(found.differs, True)) if found.differs
                  else "None.", ""]

    versions = _versions(manifests)
    lines += ["## Versions", ""]
    lines += [tables.markdown_table((["Package", "Version (all chunks)"], versions)) if versions
              else "No chunk committed yet.", ""]
    return "\n".join(lines).rstrip() + "\n"


def _paper_rows(study: Study, paper: dict) -> dict:
    """The paper's Table 2 keyed by arm: a study without arms as is; with arms, an arm run with the paper's preset
    gets its method's row (the paper's numbers are of its method as written), every other arm none."""
    if not study.has_arms:
        return paper
    return {(task, arm.name): row for arm in study.arms if arm.as_written
            for (task, method), row in paper.items() if method == arm.method}


def _arm_lines(study: Study) -> list[str]:
    """The arms table: name, method, preset, own keys, role."""
    body = [[f"`{a.name}`", a.method, a.preset or "defaults",
             ", ".join(f"{k} = {v}" for k, v in a.set) or "–", a.role or "–"] for a in study.arms]
    return ["### Arms", "", tables.markdown_table((["Arm", "Method", "Starts from", "Own keys", "Role"], body)), ""]


def _question_lines(study: Study, curves: dict, tasks: list[str]) -> list[str]:
    """Every question of the study answered side by side (``study_questions``), then IQM and profiles."""
    rcfg, seed = study.config.report, study.config.run.seed
    lines = ["## The study's questions", "",
             f"Two-sided permutation tests at alpha = {study.alpha:g} (exact below 20,000 splits, else "
             f"{study.permutations:,} Monte Carlo splits seeded from `run.seed`): stability on log(mean seed std "
             f"A / B) over the first {rcfg.stability_window:.0%} of the checkpoints (stds floored at 0.5 points), "
             "performance on the difference of mean per-seed AUC (mean success over every checkpoint). Intervals: "
             f"95% percentile bootstrap over seeds within each arm ({rcfg.bootstrap_samples} resamples; for the std "
             "ratio, resamples with fewer than two distinct seeds in an arm are redrawn, so a resample that repeats "
             "one seed cannot put -100% into the interval). A verdict is claimed at p <= alpha only; "
             "`fdrl.evaluation.study_questions` states the rule.", ""]
    if study.power:
        lines += [f"Power (fixed before the run): {study.power}", ""]
    lines += ["Every arm across tasks: the section \"Across tasks: IQM and performance profile\" below.", ""]
    for question in study.questions:
        answers = study_questions.question_answers(study, question, curves, tasks, rcfg.stability_window,
                                                   rcfg.std_ddof, rcfg.bootstrap_samples, seed)
        lines += [f"### {question.title}", ""]
        if not answers:
            lines += [f"No task has results of `{question.arm}` and of "
                      + " or ".join(f"`{a}`" for a in question.against) + " yet.", ""]
            continue
        body = [study_questions.answer_row(x, study.alpha) for x in answers]
        lines += [tables.markdown_table((study_questions.ANSWER_HEADER, body)), ""]
        arms = [question.arm, *question.against]
        header, rows = study_questions.aggregate_rows(curves, arms, tasks, rcfg.bootstrap_samples, seed)
        if rows:
            lines += ["Across tasks (rliable: IQM of per-seed AUC, stratified bootstrap 95% CI; performance profile: "
                      "the fraction of (seed, task) AUCs above each threshold):", "",
                      tables.markdown_table((header, rows)), ""]
    return lines


def write_study_readme(results: Path, paper_table: Path = PAPER_TABLE) -> Path:
    """Regenerate ``results/README.md`` (and its figures) from the committed files; returns its path."""
    path = Path(results) / "README.md"
    write_text(path, study_readme(results, paper_table))
    return path

