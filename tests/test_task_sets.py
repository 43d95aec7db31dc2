"""Task sets (paper7, mt10, mt50) and any MetaWorld v3 task as a client: resolution, errors, an mt10 smoke run."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from metaworld.env_dict import MT10_V3, MT50_V3

from fdrl.cli import main
from fdrl.config import TASKS, downstream_tasks, load_config
from fdrl.data import Episode, expert_warning
from fdrl.envs import PAPER_TASKS, TASK_SETS, resolve_tasks, task_set
from fdrl.errors import ConfigError
from fdrl.evaluation.plots import learning_curves, panel_letter
from fdrl.evaluation.results import Curves
from fdrl.evaluation.tables import WIDE_TABLE_TASKS, table2_cells


def test_sets_are_metaworlds_own_lists_and_paper7_is_the_default():
    assert task_set("paper7") == PAPER_TASKS == TASKS
    assert task_set("mt10") == tuple(MT10_V3) and len(task_set("mt10")) == 10
    assert task_set("mt50") == tuple(MT50_V3) and len(set(task_set("mt50"))) == 50
    assert set(PAPER_TASKS) < set(task_set("mt10")) < set(task_set("mt50"))
    assert load_config(None).run.tasks == list(PAPER_TASKS)  # the default is unchanged


def test_resolve_expands_sets_in_order_beside_task_names():
    assert resolve_tasks(["mt10"]) == list(MT10_V3)
    assert resolve_tasks(["paper7", "push-v3"]) == [*PAPER_TASKS, "push-v3"]
    assert resolve_tasks(["push-v3", "reach-v3"]) == ["push-v3", "reach-v3"]
    assert resolve_tasks([]) == []
    config = load_config(None, ["run.tasks=mt10", "rl.tasks=push-v3,reach-v3"])
    assert config.run.tasks == list(MT10_V3)
    assert downstream_tasks(config) == ["reach-v3", "push-v3"]  # in run.tasks (MT10's) order
    assert load_config(None, ["run.tasks=mt50", "rl.tasks=paper7"]).rl.tasks == list(PAPER_TASKS)


@pytest.mark.parametrize(("overrides", "expected"), [
    (["run.tasks=mt11"], "unknown task 'mt11' (did you mean mt10?)"),
    (["run.tasks=psh-v3"], "unknown task 'psh-v3' (did you mean push-v3?)"),
    (["run.tasks=reach-v3,pick-plce-v3"], "did you mean pick-place-v3?"),
    (["run.tasks=mt10,reach-v3"], "run.tasks lists 'reach-v3' twice"),
    (["run.tasks=paper7,mt10"], "run.tasks lists 'reach-v3' twice"),
    (["run.tasks=mt10", "rl.tasks=assembly-v3"], "rl.tasks lists 'assembly-v3', which is not a client"),
    (["run.tasks=paper7", "rl.tasks=mt10"], "rl.tasks lists 'push-v3', which is not a client"),
    (["run.tasks=[]"], "run.tasks is empty"),
])
def test_bad_task_names_are_one_line_with_the_nearest_valid_name(overrides, expected):
    with pytest.raises(ConfigError) as info:
        load_config(None, overrides)
    message = str(info.value)
    assert expected in message and "\n" not in message
    with pytest.raises(ConfigError, match="valid sets: paper7, mt10, mt50"):
        task_set("mt25")
    assert TASK_SETS == ("paper7", "mt10", "mt50")


def _episode(success: bool, expert: bool) -> Episode:
    return Episode(None, None, None, None, None, success, expert, 0)  # type: ignore[arg-type]


def test_expert_warning_names_the_rate_and_says_when_the_expert_never_succeeded():
    assert expert_warning("push-v3", [_episode(True, True), _episode(False, False)]) is None  # random misses are fine
    assert expert_warning("push-v3", [_episode(False, False)]) is None  # no expert episode
    two_of_three = expert_warning("push-v3", [_episode(True, True), _episode(False, True), _episode(True, True)])
    assert "push-v3's scripted expert succeeded in 2 of 3" in two_of_three and "(67%)" in two_of_three
    assert "no successful" not in two_of_three
    assert "succeeded in 0 of 1 collected expert episodes (0%)" in expert_warning("x-v3", [_episode(False, True)])
    assert "no successful expert behaviour" in expert_warning("x-v3", [_episode(False, True)])


def test_panel_letters_and_the_wide_table_go_past_the_paper_size():
    assert [panel_letter(i) for i in (0, 25, 26, 27, 49)] == ["a", "z", "aa", "ab", "ax"]
    row = {"method": "fdrl", "seeds": 3, "final_success": 50.0, "mean_seed_std": 4.0, "auc_of_std": 112.0,
           "std_of_auc": 9.0, "saturated": False,
           "no_success": False, "d_mean_seed_std_vs_fedavg": -25.0}
    rows = [row | {"task": t} for t in task_set("mt10")]
    header, body = table2_cells(rows)
    assert len(task_set("mt10")) > WIDE_TABLE_TASKS and len(body) == 10  # one row per task
    assert header == ["Task", "F-DRL (ours): final % / mean seed std"]
    assert body[0] == ["reach-v3", "50.0 / 4.0 (-25% vs FedAvg)"]
    assert len(table2_cells(rows[:7])[1]) == 7 and table2_cells(rows[:7])[0][1] == "Method"  # the long form


@pytest.mark.slow
def test_mt10_smoke_run_pretrains_all_ten_clients_and_trains_two_tasks(tmp_path):
    """All ten MT10 clients collect with their own experts and pretrain F-DRL; push-v3 (not one of the paper's
    seven) and reach-v3 train TD3; the report's Fig. 5 and tables hold ten clients."""
    out = tmp_path / "run"
    rc = main(["run", "--preset", "smoke", "--out", str(out), "--set", "run.tasks=mt10",
               "--set", "rl.tasks=push-v3,reach-v3", "--set", "run.methods=fdrl",
               "--set", "collect.random_episodes=1", "--set", "rl.total_steps=200", "--set", "rl.eval_every=200",
               "--set", "rl.checkpoint_every=200"])
    assert rc == 0
    for task in MT10_V3:  # each client's dataset comes from its own task's expert
        manifest = json.loads((out / "data" / task / "manifest.json").read_text())
        assert manifest["task"] == task and manifest["success_rate"]["expert"] is not None
        assert ("expert_warning" in manifest) and (manifest["expert_warning"] is None) == (
            manifest["success_rate"]["expert"] == 100.0)
    rounds = json.loads((out / "pretrain" / "fdrl" / "seed0" / "rounds" / "round_0002.json").read_text())
    assert sorted(rounds["participants"]) == sorted(MT10_V3)
    assert rounds["clients"] == list(MT10_V3) and len(rounds["similarity"]) == 10  # sim_i from the N x N cosines
    assert abs(sum(rounds["weights"]) - 1.0) < 1e-5 and len(rounds["weights"]) == 10  # eq 13: one w_i per client
    with open(out / "report" / "tables" / "stability.csv", newline="") as fh:
        assert {(r["method"], r["task"]) for r in csv.DictReader(fh)} == {("fdrl", "reach-v3"), ("fdrl", "push-v3")}
    aggregation = json.loads((out / "report" / "summary.json").read_text())["aggregation"]
    assert [a["clients"] for a in aggregation] == [10]
    assert (out / "report" / "figures" / "aggregation_weights.png").stat().st_size > 0


def test_fig4_draws_every_task_past_sixteen_panels():
    """Before task sets, Fig. 4's panel letters stopped at p: tasks past the sixteenth were left as empty panels."""
    tasks = list(task_set("mt50"))[:20]
    steps = np.array([1000, 2000])
    curves = {("fdrl", t): Curves("fdrl", t, [0], steps, np.array([[0.0, 100.0]]), np.zeros((1, 2))) for t in tasks}
    fig = learning_curves(curves, ["fdrl"], tasks)
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert titles == [f"({panel_letter(i)}) {t}" for i, t in enumerate(tasks)]
    assert sum(ax.axison for ax in fig.axes) == 20  # 4 rows of 5 panels, none blank
