"""The report on hand-made run directories in the stages' file formats (results.csv, round_XXXX.json)."""

import csv
import math

import numpy as np
import pytest

from fdrl.config import load_config
from fdrl.errors import DataError
from fdrl.evaluation.report import write_report
from fdrl.evaluation.results import load_curves, load_rounds
from fdrl.io import write_json
from fdrl.layout import RunLayout

TASKS = ["reach-v3", "drawer-open-v3", "window-open-v3"]
METHODS = ["fdrl", "fedavg", "centralized", "local", "raw"]


def write_results(layout: RunLayout, method: str, task: str, seed: int, success: list[float], every: int = 1000):
    path = layout.rl(method, task, seed) / "results.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["method", "task", "seed", "step", "success", "return"])
        for k, s in enumerate(success):
            w.writerow([method, task, seed, (k + 1) * every, s, 10 * s])


def diagnostics(ratio: float) -> dict:
    return {"val_mse_ratio": ratio, "val_wrong_action_accuracy": 0.6, "val_dynamics": 0.5 * ratio,
            "val_trivial_dynamics": 0.5, "val_z_std": 1.0}


def write_rounds(layout: RunLayout, method: str, clients: list[str], rounds: int, rng: np.random.Generator,
                 excluded_round: int | None = None, seed: int = 0):
    for r in range(1, rounds + 1):
        raw = rng.uniform(0.5, 1.5, size=len(clients)) if method == "fdrl" else np.ones(len(clients))
        weights = raw / raw.sum()
        similarity = list(rng.uniform(0.97, 1.0, size=len(clients)))
        losses = {c: [{"temporal": 1.0 / r, "causality": 2.0 / r, "variance": 0.5 ** r, "total": 3.5 / r}] * 2
                  for c in clients}
        diag = {c: diagnostics(1.5 - r / rounds) for c in clients}
        if r == excluded_round:
            weights[0], similarity[0] = 0.0, None
            weights = weights / weights.sum()
            losses.pop(clients[0])
            diag.pop(clients[0])
        write_json(layout.rounds(method, seed) / f"round_{r:04d}.json",
                   {"round": r, "method": method, "clients": clients, "weights": list(weights),
                    "similarity": similarity, "losses": losses, "diagnostics": diag})


def read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def make_run(tmp_path, checkpoints: int = 10, seeds: int = 3):
    config = load_config("smoke", [f"run.tasks={','.join(TASKS)}", f"rl.seeds={seeds}"])
    layout = RunLayout(tmp_path)
    rng = np.random.default_rng(0)
    ramp = np.linspace(0, 100, checkpoints)
    for method in METHODS:
        for task in TASKS:
            for seed in range(seeds):
                noise = rng.normal(0, 5 if method == "fdrl" else 15, checkpoints)
                curve = 100.0 * np.ones(checkpoints) if task == "reach-v3" else np.clip(ramp + noise, 0, 100)
                write_results(layout, method, task, seed, list(curve))
    for method in ("fdrl", "fedavg"):
        write_rounds(layout, method, TASKS, 6, rng, excluded_round=3)
        write_json(layout.final_fit(method), {"epochs": 20, "clients": {
            c: {"before": diagnostics(1.2), "after": diagnostics(0.8)} for c in TASKS}})
    write_rounds(layout, "centralized", ["pooled"], 6, rng)
    write_json(tmp_path / "stages" / "timing.json", {"collect": 1.5, "pretrain/fdrl": 3.25})
    return config, layout


def test_report_writes_every_file_with_real_numbers(tmp_path):
    config, layout = make_run(tmp_path)
    path = write_report(config, layout)
    out = layout.report
    assert path == out / "index.html"
    for name in ["index.md", "index.html", "summary.json", "figures/learning_curves.png",
                 "figures/aggregation_weights.png", "figures/pretraining_losses_fdrl_seed0.png",
                 "figures/pretraining_losses_fedavg_seed0.png", "figures/pretraining_losses_centralized_seed0.png",
                 "figures/representation_diagnostics_fdrl.png", "figures/representation_diagnostics_fedavg.png",
                 "figures/representation_diagnostics_centralized.png",
                 "tables/stability.csv", "tables/stability.md", "tables/aggregate.csv", "tables/aggregate.md",
                 "tables/aggregation.csv", "tables/aggregation.md", "tables/diagnostics.csv", "tables/final_fit.csv"]:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    html = (out / "index.html").read_text()
    assert html.count("data:image/png;base64,") == 8  # self-contained: every figure embedded
    assert "src='figures" not in html
    md = (out / "index.md").read_text()
    assert "](figures/learning_curves.png)" in md
    assert "pretrain/fdrl" in md and "3.2" in md  # wall time per stage
    assert "metaworld" in md and "[federation]" in md  # versions and config
    rows = read_csv(out / "tables" / "stability.csv")
    assert len(rows) == len(TASKS) * len(METHODS)
    reach = [r for r in rows if r["task"] == "reach-v3"]
    assert all(r["saturated"] == "True" and float(r["final_success"]) == 100.0 for r in reach)
    drawer_fdrl = next(r for r in rows if r["task"] == "drawer-open-v3" and r["method"] == "fdrl")
    assert drawer_fdrl["saturated"] == "False"
    assert float(drawer_fdrl["d_mean_seed_std_vs_fedavg"]) < 0  # fdrl was made less noisy than fedavg
    assert all(r["d_auc_of_std_vs_fedavg"] == "" for r in rows if r["method"] != "fdrl")
    # Table 2 recomputed here from the results.csv files (window = 7 of 10 checkpoints, population std)
    for r in rows:
        curves = np.array([[float(row["success"]) for row in read_csv(layout.rl(r["method"], r["task"], seed) /
                                                                      "results.csv")] for seed in range(3)])
        head = curves[:, :7]
        assert int(r["window"]) == 7
        assert float(r["mean_seed_std"]) == pytest.approx(head.std(axis=0).mean(), rel=1e-5, abs=1e-6)
        assert float(r["auc_of_std"]) == pytest.approx(head.std(axis=0).sum(), rel=1e-5, abs=1e-6)
        assert float(r["std_of_auc"]) == pytest.approx(head.sum(axis=1).std(), rel=1e-5, abs=1e-6)
        assert float(r["final_success"]) == pytest.approx(curves[:, -1].mean(), rel=1e-5)
    by_key = {(r["method"], r["task"]): r for r in rows}
    for task in TASKS[1:]:
        ours, ref = (float(by_key[(m, task)]["mean_seed_std"]) for m in ("fdrl", "fedavg"))
        assert float(by_key[("fdrl", task)]["d_mean_seed_std_vs_fedavg"]) == pytest.approx(100 * (ours - ref) / ref,
                                                                                            rel=1e-4)
    aggregate = read_csv(out / "tables" / "aggregate.csv")
    assert [r["method"] for r in aggregate] == METHODS
    for r in aggregate:  # IQM and mean of the 3 seeds x 3 tasks final successes, by hand
        final = np.sort([float(read_csv(layout.rl(r["method"], t, seed) / "results.csv")[-1]["success"])
                         for t in TASKS for seed in range(3)])
        # 9 scores: rliable's IQM (scipy's trim_mean at 25%) drops int(0.25 x 9) = 2 from each end
        middle = final[2:7].mean()
        assert float(r["iqm"]) == pytest.approx(middle, rel=1e-5)
        assert float(r["mean"]) == pytest.approx(final.mean(), rel=1e-5)
        assert float(r["iqm_low"]) <= float(r["iqm"]) <= float(r["iqm_high"])
    assert float(drawer_fdrl["d_mean_seed_std_vs_fedavg_low"]) <= float(drawer_fdrl["d_mean_seed_std_vs_fedavg"])
    assert float(drawer_fdrl["d_std_of_auc_vs_fedavg_high"]) >= float(drawer_fdrl["d_std_of_auc_vs_fedavg_low"])
    assert drawer_fdrl["bootstrap_samples"] == str(config.report.bootstrap_samples)
    assert "Is F-DRL's change against FedAvg more than noise?" in md and "[95% CI]" in md
    assert "## Deviations from the paper" in md and "rl.actor_preactivation_penalty" in md
    # results lead: the run summary, Table 2 and the paper's beside it, then the deviations
    titles = [line.removeprefix("## ") for line in md.splitlines() if line.startswith("## ")]
    assert titles[0] == "Run" and titles[1].startswith("Table 2 analogue")
    assert titles[2:4] == ["Table 2: ours beside the paper's", "Deviations from the paper"]
    # the deviations of the method stay in view; the values the paper leaves open fold away (Markdown and HTML)
    section = md.split("## Deviations from the paper")[1].split("\n## ")[0]
    visible, folded = section.split("<details><summary>Values the paper leaves open (")
    assert "| rl.actor_preactivation_penalty | 0.1 | 0.0 | ours | result |" in visible
    assert "| collect.expert_action_noise |" in folded and folded.rstrip().endswith("</details>")
    assert html.count("<details><summary>Values the paper leaves open (") == html.count("<details>") == 1
    diag = read_csv(out / "tables" / "diagnostics.csv")
    assert {(r["method"], r["client"]) for r in diag} >= {("fdrl", t) for t in TASKS}
    assert all(r["round"] == "6" and float(r["val_mse_ratio"]) == pytest.approx(0.5) for r in diag)
    fits = read_csv(out / "tables" / "final_fit.csv")
    assert len(fits) == 2 * len(TASKS) and all(float(r["after_val_mse_ratio"]) == 0.8 for r in fits)
    assert "1.200 → 0.800" in md
    weights = {r["method"]: r for r in read_csv(out / "tables" / "aggregation.csv")}
    assert float(weights["fedavg"]["min_effective_clients"]) == pytest.approx(2.0)  # round 3 excluded one of 3
    assert float(weights["fedavg"]["max_weight"]) == pytest.approx(0.5)


def test_report_on_an_empty_run_says_so(tmp_path):
    config = load_config("smoke")
    layout = RunLayout(tmp_path)
    write_report(config, layout)
    md = (layout.report / "index.md").read_text()
    assert "no RL results yet" in md
    assert "No pretraining round logs yet" in md
    assert "no final-fit records" in md and "No per-round diagnostics logged yet" in md
    assert (layout.report / "figures" / "learning_curves.png").is_file()


def test_partial_run_aligns_seeds_on_common_checkpoints(tmp_path):
    layout = RunLayout(tmp_path)
    write_results(layout, "fdrl", "reach-v3", 0, [10, 20, 30, 40])
    write_results(layout, "fdrl", "reach-v3", 1, [0, 40])  # still training
    curves = load_curves(layout, ["fdrl", "raw"], ["reach-v3"])
    assert list(curves) == [("fdrl", "reach-v3")]
    c = curves[("fdrl", "reach-v3")]
    assert c.seeds == [0, 1]
    np.testing.assert_array_equal(c.steps, [1000, 2000])
    np.testing.assert_array_equal(c.success, [[10, 20], [0, 40]])
    np.testing.assert_array_equal(c.returns, [[100, 200], [0, 400]])


def test_round_logs_stack_into_arrays_with_nan_for_excluded_clients(tmp_path):
    layout = RunLayout(tmp_path)
    write_rounds(layout, "fdrl", TASKS, 4, np.random.default_rng(0), excluded_round=2)
    r = load_rounds(layout, "fdrl")
    assert r.rounds == [1, 2, 3, 4] and r.clients == TASKS
    assert r.weights.shape == (4, 3) and r.similarity.shape == (4, 3)
    np.testing.assert_allclose(r.weights.sum(axis=1), 1.0)
    assert math.isnan(r.similarity[1, 0])
    assert r.losses["reach-v3"]["temporal"][0] == pytest.approx(1.0)
    assert math.isnan(r.losses["reach-v3"]["temporal"][1])
    assert r.losses["drawer-open-v3"]["causality"][3] == pytest.approx(0.5)
    assert r.diagnostics["drawer-open-v3"]["val_mse_ratio"][3] == pytest.approx(0.5)
    assert math.isnan(r.diagnostics["reach-v3"]["val_mse_ratio"][1])
    assert load_rounds(layout, "fedavg").weights is None


def test_fig5_and_diagnostics_have_one_row_per_pretraining_seed(tmp_path):
    from fdrl.evaluation.report import load_pretraining

    config = load_config("smoke", [f"run.tasks={','.join(TASKS)}", "rl.seeds=2", "federation.pretrain_per_seed=true",
                                   "run.methods=fdrl,fedavg"])
    layout = RunLayout(tmp_path)
    rng = np.random.default_rng(0)
    for seed in (0, 1):
        write_rounds(layout, "fdrl", TASKS, 3, rng, seed=seed)
    pre = load_pretraining(config, layout)
    assert [(r.method, r.seed) for r in pre.weight_rounds] == [("fdrl", 0), ("fdrl", 1)]
    write_report(config, layout)
    rows = read_csv(layout.report / "tables" / "aggregation.csv")
    assert [(r["method"], r["seed"]) for r in rows] == [("fdrl", "0"), ("fdrl", "1")]
    assert {r["seed"] for r in read_csv(layout.report / "tables" / "diagnostics.csv")} == {"0", "1"}


def test_report_follows_rl_tasks(tmp_path):
    config = load_config("smoke", [f"run.tasks={','.join(TASKS)}", "rl.seeds=2", "rl.tasks=drawer-open-v3"])
    layout = RunLayout(tmp_path)
    for method in ("fdrl", "fedavg"):
        for task in TASKS:
            for seed in range(2):
                write_results(layout, method, task, seed, [0.0, 50.0 * seed, 100.0])
    write_report(config, layout)
    rows = read_csv(layout.report / "tables" / "stability.csv")
    assert {r["task"] for r in rows} == {"drawer-open-v3"}


def test_malformed_results_csv_is_a_one_line_data_error(tmp_path):
    layout = RunLayout(tmp_path)
    path = layout.rl("fdrl", "reach-v3", 0) / "results.csv"
    path.parent.mkdir(parents=True)
    path.write_text("method,task,seed,step,success\nfdrl,reach-v3,0,1000,50\n")
    with pytest.raises(DataError, match="lacks column"):
        load_curves(layout, ["fdrl"], ["reach-v3"])


def test_report_is_current_until_an_input_changes(tmp_path):
    from fdrl.evaluation.report import report_is_current

    config, layout = make_run(tmp_path, checkpoints=4, seeds=2)
    assert not report_is_current(layout)
    write_report(config, layout)
    assert report_is_current(layout)
    write_results(layout, "raw", "reach-v3", 2, [0.0, 50.0, 100.0, 100.0])  # a stage wrote a new result
    assert not report_is_current(layout)
    write_report(config, layout)
    assert report_is_current(layout)
    (layout.report / "index.html").unlink()
    assert not report_is_current(layout)


def test_tasks_without_any_success_are_flagged(tmp_path):
    from fdrl.evaluation.tables import stability_table

    config = load_config("smoke", ["run.tasks=reach-v3,drawer-close-v3", "rl.seeds=2"])
    layout = RunLayout(tmp_path)
    for method in ("fdrl", "fedavg"):
        for seed in range(2):
            write_results(layout, method, "reach-v3", seed, [0.0, 0.0, 0.0, 0.0])
            write_results(layout, method, "drawer-close-v3", seed, [0.0, 50.0 * seed, 0.0, 100.0])
    rows = stability_table(load_curves(layout, ["fdrl", "fedavg"], config.run.tasks), ["fdrl", "fedavg"],
                           config.run.tasks, config.report)
    flags = {(r["task"], r["method"]): (r["no_success"], r["saturated"]) for r in rows}
    assert flags[("reach-v3", "fdrl")] == (True, False)
    assert flags[("drawer-close-v3", "fedavg")] == (False, False)


def test_write_round_logs_diagnostics_to_tensorboard(tmp_path, monkeypatch):
    from fdrl.federation import records

    seen = {}
    monkeypatch.setattr(records, "log_scalars", lambda directory, step, scalars: seen.update(scalars))
    log = {"round": 1, "clients": ["reach-v3"], "weights": [1.0], "similarity": [1.0], "excluded": {},
           "effective_clients": 1.0, "similarity_spread": 0.0, "losses": {"reach-v3": [{"total": 2.0}]},
           "diagnostics": {"reach-v3": diagnostics(0.7)}}
    records.write_round(RunLayout(tmp_path), "fdrl", log)
    assert seen["diagnostic_val_mse_ratio/reach-v3"] == pytest.approx(0.7)
    assert seen["diagnostic_val_wrong_action_accuracy/reach-v3"] == pytest.approx(0.6)
    assert seen["loss_total/reach-v3"] == 2.0


def test_run_report_puts_table2_beside_the_papers_values(tmp_path):
    """Hand-computed cells against results/paper/table2.csv (drawer-open: fedavg 99.79 / 20.11 / 562.94, fdrl
    98.65 / 7.72 / 216.12); reach is not in the paper; 10 checkpoints -> a window of 7, population std."""
    config = load_config("smoke", ["run.tasks=drawer-open-v3,reach-v3", "run.methods=fdrl,fedavg", "rl.seeds=2"])
    layout = RunLayout(tmp_path)
    curves = {("fedavg", 0): [0.0] * 9 + [100.0], ("fedavg", 1): [40.0] * 9 + [100.0],
              ("fdrl", 0): [50.0] * 10, ("fdrl", 1): [50.0] * 10}
    for (method, seed), success in curves.items():
        for task in ("drawer-open-v3", "reach-v3"):
            write_results(layout, method, task, seed, success)
    write_report(config, layout)
    md = (layout.report / "index.md").read_text()
    section = md.split("## Table 2: ours beside the paper's")[1].split("\n## ")[0]
    # fedavg: final (100 + 100) / 2; seed std |0 - 40| / 2 = 20 at each of the 7 window checkpoints, AUC std 7 x 20;
    # each seed's area 0 and 280 -> std of AUC 140
    assert "| drawer-open-v3 | FedAvg | 2 | 100.00 / 99.79 | 20.00 / 20.11 | 140.00 / 562.94 | 140.00 | 7 of 10 |" \
        in section
    assert "|  | F-DRL (ours) | 2 | 50.00 / 98.65 | 0.00 / 7.72 | 0.00 / 216.12 | 0.00 | 7 of 10 |" in section
    assert "| reach-v3 | FedAvg | 2 | 100.00 / not in paper |" in section
    assert "2 seed(s) x 300 steps, 100-step episodes" in section
    differing = {line.split("|")[1].strip() for line in section.splitlines() if line.startswith("| drawer-open-v3/")}
    # within the band: fedavg's final success (|0.21| <= 10) and mean seed std (|0.11| <= max(2.5, 10.06));
    # F-DRL's std (0) is below FedAvg's (20) as in the paper (7.72 < 20.11): no ordering difference
    assert differing == {"drawer-open-v3/fedavg/auc_std", "drawer-open-v3/fdrl/final_success",
                         "drawer-open-v3/fdrl/mean_seed_std", "drawer-open-v3/fdrl/auc_std"}


def test_run_report_without_a_paper_task_and_its_cost_section(tmp_path):
    config = load_config("smoke", ["run.tasks=reach-v3", "run.methods=raw", "rl.seeds=2"])
    layout = RunLayout(tmp_path)
    for seed in range(2):
        write_results(layout, "raw", "reach-v3", seed, [0.0, 100.0])
    write_json(tmp_path / "stages" / "timing.json", {"collect": 2.0, "train/raw": 10.0})
    write_json(tmp_path / "stages" / "cost.json", {"train/raw": {"cpu_s": 18.5, "load_1min": 3.25,
                                                                 "machine": "2/2 cores, Test CPU"}})
    write_report(config, layout)
    md = (layout.report / "index.md").read_text()
    assert "None of this run's downstream tasks (reach-v3) is in the paper's Table 2 (drawer-open-v3, " \
           "window-open-v3)" in md
    cost = md.split("## Cost")[1].split("\n## ")[0]
    assert "| collect | 2.0 | – | – | – |" in cost  # a stage recorded before cost.json existed: wall time only
    assert "| train/raw | 10.0 | 18.5 | 3.2 | 2/2 cores, Test CPU |" in cost
    assert "| total | 12.0 | 18.5 |" in cost
