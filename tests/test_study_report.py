"""A study's README sections of figures and per-arm tables (``fdrl.evaluation.study_sections``) and ``fdrl diagnose``
per arm (``fdrl.diagnose.study_tree``): hand-computed curves, CIs and IQMs, then a real tiny study of arms run in
chunks (some left out, one arm partial), diagnosed per arm on its results tree and on its work directory."""

from __future__ import annotations

import csv
import shutil
import statistics
from pathlib import Path

import numpy as np
import pytest
from matplotlib import pyplot as plt

from fdrl.cli import main
from fdrl.diagnose.files import FILES
from fdrl.diagnose.study_tree import arm_targets, is_study
from fdrl.evaluation import plots, study_sections
from fdrl.evaluation.metrics import aggregate_across_tasks
from fdrl.evaluation.results import Curves
from fdrl.evaluation.study_report import study_readme
from fdrl.layout import open_run_dir
from fdrl.study import run_study
from fdrl.study_arms import load_study, read_study

from .test_study import ARMS_STUDY

T_975_1 = 12.706204736174698
"""Student's t quantile 0.975 with 1 degree of freedom (two seeds)."""
PNG = b"\x89PNG\r\n\x1a\n"
TABLE2 = Path(__file__).resolve().parents[1] / "results" / "table2"
"""The committed Table 2 study (without arms: its methods are its arms; its diagnosis at the tree's root)."""


def curves(method: str, task: str, seeds: list[int], success: list[list[float]], steps=(100, 200)) -> Curves:
    values = np.array(success, dtype=np.float64)
    return Curves(method, task, seeds, np.array(steps), values, np.zeros_like(values))


# ----------------------------------------------------------------------------- by hand


def test_a_two_seed_curve_mean_and_t_interval_by_hand():
    c = curves("raw", "reach-v3", [0, 1], [[50, 0], [55, 100]])
    rows = plots.curve_rows({("raw", "reach-v3"): c}, ["raw"], ["reach-v3"])
    # checkpoint 100: mean 52.5, s = 5 / sqrt(2), half width t * s / sqrt(2) = t * 5 / 2
    assert [r["mean_success"] for r in rows] == [52.5, 50.0] and [r["seeds"] for r in rows] == [2, 2]
    assert rows[0]["ci_low"] == pytest.approx(52.5 - T_975_1 * 2.5)
    assert rows[0]["ci_high"] == pytest.approx(52.5 + T_975_1 * 2.5)
    assert rows[1]["ci_high"] == pytest.approx(50 + T_975_1 * 50)  # unclipped (the figure clips its band)
    one = plots.curve_rows({("raw", "reach-v3"): curves("raw", "reach-v3", [3], [[10, 20]])}, ["raw"], ["reach-v3"])
    assert [r["mean_success"] for r in one] == [10, 20] and all(np.isnan(r["ci_low"]) for r in one)
    # the figure draws exactly these means
    fig = plots.learning_curves({("raw", "reach-v3"): c}, ["raw"], ["reach-v3"], labels={"raw": "raw (2 seeds)"})
    assert list(fig.axes[0].lines[0].get_ydata()) == [52.5, 50.0]
    assert [t.get_text() for t in fig.legends[0].get_texts()] == ["raw (2 seeds)"]
    plt.close(fig)


def test_per_seed_auc_iqm_and_which_arms_enter_the_aggregate_by_hand():
    tasks = ["reach-v3", "drawer-close-v3"]
    data = {  # constant curves: each seed's AUC is its value
        ("a", "reach-v3"): curves("a", "reach-v3", [0, 1], [[10, 10], [20, 20]]),
        ("a", "drawer-close-v3"): curves("a", "drawer-close-v3", [0, 1], [[30, 30], [40, 40]]),
        ("b", "reach-v3"): curves("b", "reach-v3", [0, 1], [[0, 100], [50, 50]]),  # no drawer-close: left out
        ("c", "reach-v3"): curves("c", "reach-v3", [0, 1], [[0, 0], [60, 80]]),
        ("c", "drawer-close-v3"): curves("c", "drawer-close-v3", [1], [[90, 100]]),  # seed 1 only on both tasks
    }
    scores, left_out = study_sections.arm_scores(data, ["a", "b", "c", "d"], tasks)
    assert left_out == ["b"] and list(scores) == ["a", "c"]
    assert scores["a"].tolist() == [[10, 30], [20, 40]] and scores["c"].tolist() == [[70, 95]]
    iqm = aggregate_across_tasks(scores, reps=200)
    # IQM of {10, 20, 30, 40}: the middle half, (20 + 30) / 2
    assert iqm["a"].iqm == pytest.approx(25) and iqm["a"].mean == pytest.approx(25)
    assert iqm["a"].iqm_low <= 25 <= iqm["a"].iqm_high and (iqm["a"].runs, iqm["a"].tasks) == (2, 2)
    labels = study_sections.arm_labels(data, ["a", "b", "c"], tasks, seeds=2)
    assert labels["a"] == "a" and labels["b"] == "b"  # b has both seeds on the one task it has
    assert labels["c"] == "c (reach-v3: 2, drawer-close-v3: 1 of 2 seeds)"
    assert study_sections.arm_labels({("x", "reach-v3"): data[("c", "drawer-close-v3")]}, ["x"], ["reach-v3"],
                                     seeds=5) == {"x": "x (1 of 5 seeds)"}


def test_only_committed_seeds_are_kept():
    c = curves("raw", "reach-v3", [0, 1, 2], [[0, 0], [10, 10], [20, 20]])
    kept = study_sections.committed_curves({("raw", "reach-v3"): c, ("sale", "reach-v3"): c},
                                           {("raw", "reach-v3"): {0, 2}})
    assert list(kept) == [("raw", "reach-v3")] and kept[("raw", "reach-v3")].seeds == [0, 2]
    assert kept[("raw", "reach-v3")].success.tolist() == [[0, 0], [20, 20]]


# ----------------------------------------------------------------------------- a real study of arms

STUDY = ARMS_STUDY.replace('tasks = ["reach-v3"]\ntotal_steps', 'tasks = ["reach-v3", "drawer-close-v3"]\ntotal_steps')
STUDY = STUDY.split("[[study.arms]]")[0] + """[[study.arms]]
name = "raw"
method = "raw"

[[study.arms]]
name = "fedavg-mix"
method = "fedavg"
set = { "federation.global_mix" = 0.5 }

[[study.arms]]
name = "fdrl-x"
method = "fdrl"
set = { "representation.output_norm" = "avg_l1" }

[[study.arms]]
name = "fedavg-later"
method = "fedavg"
set = { "federation.global_mix" = 0.25 }
"""
ONLY = ["pretrain/fedavg-mix", "pretrain/fdrl-x", "train/raw/*", "train/fedavg-mix/*/seed0"]
"""Chunks run: every raw seed, fedavg-mix's seed 0 (partial: 1 of 2), fdrl-x pretrained only, fedavg-later not."""


@pytest.fixture(scope="module")
def study_tree(tmp_path_factory):
    base = tmp_path_factory.mktemp("arms")
    path = base / "study.toml"
    path.write_text(STUDY.replace("SPLIT", "1"))
    study = load_study(file=path)
    results, work = base / "results", base / "work"
    outcomes = run_study(study, work, results, ONLY)
    assert sum(o.ran for o in outcomes) == 2 + 4 + 2
    # results files without their chunk's manifest (an export cut short): never shown, on an arm with no train chunk
    # committed and on the partial arm's uncommitted seed
    for arm, seed in (("fdrl-x", 0), ("fedavg-mix", 1)):
        stray = results / "rl" / arm / "reach-v3" / f"seed{seed}" / "results.csv"
        stray.parent.mkdir(parents=True)
        shutil.copyfile(results / "rl" / "raw" / "reach-v3" / "seed0" / "results.csv", stray)
    assert main(["diagnose", str(results), "--data-cache", str(base / "cache")]) == 0
    return results, work, base


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_diagnose_learns_the_arms_of_a_results_tree_and_of_a_work_directory(study_tree, tmp_path, capsys):
    results, work, base = study_tree
    assert is_study(results) and is_study(work) and not is_study(results / "chunks" / "pretrain")
    targets, waiting = arm_targets(results)
    assert [(t.arm, t.method, t.directory) for t in targets] == [("fedavg-mix", "fedavg", "fedavg-mix"),
                                                                 ("fdrl-x", "fdrl", "fdrl-x")]
    assert waiting == [("fedavg-later", "pretrain/fedavg-later not committed")]
    assert targets[0].config.federation.global_mix == 0.5 and targets[1].config.representation.output_norm == "avg_l1"
    for arm in ("fedavg-mix", "fdrl-x"):
        for name in FILES.values():
            assert (results / "diagnose" / arm / name).stat().st_size > 0
    rows = _rows(results / "diagnose" / "fedavg-mix" / FILES["clients"])
    assert {(r["method"], r["seed"], r["client"]) for r in rows} == {
        ("fedavg-mix", str(k), t) for k in (0, 1) for t in ("reach-v3", "drawer-close-v3")}
    # the held-out rows collected for the tree are the pretraining's own: F_phi's ratio as its final fit recorded
    assert "on 4 of the 4 clients that have one." in (results / "diagnose" / "fdrl-x" / FILES["markdown"]).read_text()
    verdicts = {(v["check"]): v for v in _rows(results / "diagnose" / "fedavg-mix" / FILES["verdicts"])
                if v["client"] == "all" and v["seed"] == "0"}
    assert verdicts["effective clients"]["status"] == "n/a"  # FedAvg by design: the arm's method decides
    # the work directory: each pretrain chunk's run directory, from its own data/, gives the same numbers
    capsys.readouterr()
    assert main(["diagnose", str(work), "--out", str(tmp_path / "work-diagnose")]) == 0
    assert "not diagnosed yet" not in capsys.readouterr().out
    for arm in ("fedavg-mix", "fdrl-x"):
        assert _rows(tmp_path / "work-diagnose" / arm / FILES["clients"]) == \
            _rows(results / "diagnose" / arm / FILES["clients"])
    assert "from the run directory's data/" in (tmp_path / "work-diagnose" / "fdrl-x" / FILES["markdown"]).read_text()
    # nothing committed to diagnose: one line
    empty = tmp_path / "empty"
    shutil.copytree(results, empty, ignore=shutil.ignore_patterns("diagnose"))
    for manifest in (empty / "chunks" / "pretrain").glob("*.json"):
        manifest.unlink()
    assert main(["diagnose", str(empty)]) == 2
    err = capsys.readouterr().err.strip()
    assert "has no pretraining to diagnose yet" in err and "fdrl-x: pretrain/fdrl-x not committed" in err
    assert "\n" not in err and "Traceback" not in err


def test_the_readme_shows_figures_aggregates_and_health_per_arm(study_tree):
    results, _, _ = study_tree
    readme = study_readme(results)
    figures = results / "figures"
    for name in ("learning_curves.png", "aggregate.png", "aggregation_weights_fedavg-mix.png",
                 "aggregation_weights_fdrl-x.png"):
        assert (figures / name).read_bytes()[:8] == PNG, name
        assert plt.imread(figures / name).ndim == 3
        assert f"](figures/{name})" in readme
    assert not (figures / "aggregation_weights.png").exists()
    # Fig. 4: committed seeds only, the partial arm labelled, the arm without train chunks named
    assert "Partial (fewer than the protocol's 2 seeds): fedavg-mix (1 of 2 seeds)." in readme
    assert "Not drawn (no train chunk committed yet): `fdrl-x`, `fedavg-later`." in readme
    rows = _rows(figures / "learning_curves.csv")
    assert {(r["method"], r["task"]) for r in rows} == {(a, t) for a in ("raw", "fedavg-mix")
                                                        for t in ("reach-v3", "drawer-close-v3")}
    for row in rows:  # by hand from the committed results.csv files
        seeds = [0, 1] if row["method"] == "raw" else [0]
        values = [float(next(r["success"] for r in _rows(results / "rl" / row["method"] / row["task"] / f"seed{k}"
                                                               / "results.csv") if r["step"] == row["step"]))
                  for k in seeds]
        assert float(row["mean_success"]) == pytest.approx(sum(values) / len(values), rel=1e-5)  # %.6g in the CSV
        assert row["seeds"] == str(len(seeds))
        if len(values) == 2:
            half = T_975_1 * abs(values[0] - values[1]) / 2
            assert float(row["ci_high"]) == pytest.approx(sum(values) / 2 + half, rel=1e-5)
        else:
            assert row["ci_low"] == row["ci_high"] == ""  # one seed: no interval (NaN is an empty cell)
    # across tasks: every arm with both tasks, its own seed count
    assert "## Across tasks: IQM and performance profile" in readme
    assert "| `raw` | 2 x 2 |" in readme and "| `fedavg-mix` | 1 x 2 |" in readme
    # raw's IQM by hand: each (seed, task) AUC is the mean success over its checkpoints; the IQM of the four is the
    # mean of the middle two, its mean the mean of all four
    aucs = sorted(statistics.mean(float(r["success"]) for r in _rows(results / "rl" / "raw" / t / f"seed{k}"
                                                                     / "results.csv"))
                  for k in (0, 1) for t in ("reach-v3", "drawer-close-v3"))
    row = next(line for line in readme.splitlines() if line.startswith("| `raw` | 2 x 2 |"))
    assert row.split(" | ")[2].startswith(f"{(aucs[1] + aucs[2]) / 2:.1f} [")
    assert row.split(" | ")[3].startswith(f"{statistics.mean(aucs):.1f} [")
    # Fig. 5: one heat map per federated arm with a committed pretraining
    assert "No pretraining committed yet: `fedavg-later`." in readme
    # fdrl diagnose per arm: the headline numbers are the medians of diagnose.csv
    clients = _rows(results / "diagnose" / "fdrl-x" / FILES["clients"])
    scale = [float(r["z_scale"]) for r in clients]
    ratio = statistics.median(float(r["mse_ratio"]) for r in clients)
    row = next(line for line in readme.splitlines() if line.startswith("| `fdrl-x` | 2 x 2 |"))
    assert f"| {statistics.median(scale):.3g} [{min(scale):.3g}–{max(scale):.3g}] |" in row
    assert f"| {ratio:.3g} |" in row and "x ln 2 |" in row
    assert "| `fedavg-mix` | client encoders |" in readme
    assert "Not diagnosed yet, pretraining not committed: `fedavg-later`." in readme
    assert "No pretrained representation to diagnose: `raw`." in readme
    assert "Not diagnosed yet, pretraining committed" not in readme  # both committed pretrainings are diagnosed
    assert study_readme(results) == readme  # the same files, the same bytes


def test_an_arm_committed_but_not_diagnosed_is_named_with_the_command(study_tree, tmp_path):
    results, _, _ = study_tree
    copy = tmp_path / "results"
    shutil.copytree(results, copy, ignore=shutil.ignore_patterns("fdrl-x"))  # (drops pretrain/, rl/, diagnose/)
    shutil.copytree(results / "pretrain" / "fdrl-x", copy / "pretrain" / "fdrl-x")
    readme = study_readme(copy)
    assert "Not diagnosed yet, pretraining committed: `fdrl-x` (`fdrl diagnose <this directory>` writes " \
           "`diagnose/<arm>/`)." in readme
    assert "| `fedavg-mix` | 2 x 2 |" in readme and "| `fdrl-x` | 2 x 2 |" not in readme


def test_a_study_without_arms_reads_its_diagnosis_from_the_trees_root():
    config, _ = open_run_dir(TABLE2)
    study = read_study(TABLE2, config)
    manifests = {f"pretrain/{m}": {} for m in ("centralized", "fedavg", "fdrl")}
    text = "\n".join(study_sections.health_lines(study, TABLE2, manifests))
    assert "read from this directory (`diagnose.md` there" in text and "Not diagnosed yet" not in text
    assert "No pretrained representation to diagnose: `local`, `raw`." in text
    clients = [r for r in _rows(TABLE2 / FILES["clients"]) if r["method"] == "fdrl"]
    scale = [float(r["z_scale"]) for r in clients]
    ratio = statistics.median(float(r["mse_ratio"]) for r in clients)
    row = next(line for line in text.splitlines() if line.startswith("| `fdrl` | 3 x 7 |"))
    assert f"| {statistics.median(scale):.3g} [{min(scale):.3g}–{max(scale):.3g}] | " in row
    assert f"| {ratio:.3g} |" in row and "x ln 2 |" in row
    summary = {r["check"]: r for r in _rows(TABLE2 / FILES["summary"]) if r["method"] == "fdrl"}
    check = summary["F_phi vs trivial"]
    assert f"| `fdrl` | F_phi vs trivial | {check['unhealthy']} of {check['of']} | {check['verdicts']} |" in text
