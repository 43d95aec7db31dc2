"""`fdrl run --preset smoke` end to end: every stage, every method, every report file; a rerun does no work.

Real MetaWorld, real pretraining and TD3 at the smoke preset's tiny sizes (the preset must stay <= 2 min).
Skipped only while a stage module has not landed yet.
"""

import csv
import importlib.util
import json

import pytest

from fdrl.cli import main
from fdrl.config import load_config

MISSING = [m for m in ("fdrl.federation.stage", "fdrl.rl.stage", "fdrl.evaluation.report")
           if importlib.util.find_spec(m) is None]
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(bool(MISSING), reason=f"stage module(s) not built yet: {', '.join(MISSING)}")]


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("smoke") / "run"
    rc = main(["run", "--preset", "smoke", "--out", str(out)])
    assert rc == 0
    return out


def test_smoke_run_writes_every_report_file(smoke_run):
    config = load_config("smoke")
    report = smoke_run / "report"
    expected = ["index.md", "index.html", "summary.json", "figures/learning_curves.png",
                "figures/aggregation_weights.png", "tables/stability.csv", "tables/stability.md",
                "tables/aggregate.csv", "tables/aggregate.md", "tables/aggregation.csv", "tables/aggregation.md"]
    pretrained = ("fdrl", "fedavg", "centralized")
    expected += [f"figures/pretraining_losses_{m}_seed0.png" for m in pretrained]
    expected += ["tables/diagnostics.csv", "tables/final_fit.csv"]
    expected += [f"figures/representation_diagnostics_{m}.png" for m in pretrained  # where round logs have them
                 if "diagnostics" in json.loads((smoke_run / "pretrain" / m / "seed0" / "rounds" /
                                                 "round_0001.json").read_text())]
    for name in expected:
        assert (report / name).is_file() and (report / name).stat().st_size > 0, name
    with open(report / "tables" / "stability.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert {(r["method"], r["task"]) for r in rows} == {(m, t) for m in config.run.methods for t in config.run.tasks}
    for r in rows:  # one seed of one evaluation episode (smoke): 0 or 100 percent
        assert float(r["final_success"]) in (0.0, 100.0)
    summary = json.loads((report / "summary.json").read_text())
    assert {w["method"] for w in summary["aggregation"]} >= {"fdrl", "fedavg"}
    assert all(w["rounds"] == config.federation.rounds for w in summary["aggregation"])
    timing = json.loads((smoke_run / "stages" / "timing.json").read_text())
    assert {"collect", "pretrain/fdrl", "diagnose", "train/raw", "report"} <= set(timing)
    # fdrl diagnose after pretraining: every pretrained (method, client), and the report's section from its CSV
    with open(smoke_run / "diagnose" / "diagnose.csv", newline="") as fh:
        diagnosed = {(r["method"], r["client"]) for r in csv.DictReader(fh)}
    assert diagnosed == {(m, t) for m in pretrained for t in config.run.tasks}
    # CPU time per stage, also for the train stages that ran in worker processes (rl.parallel_methods)
    cost = json.loads((smoke_run / "stages" / "cost.json").read_text())
    assert set(cost) == set(timing)
    assert all(c["cpu_s"] > 0 and "cores" in c["machine"] for c in cost.values())
    md = (report / "index.md").read_text()
    assert "| train/raw | " in md.split("## Cost")[1]
    # the smoke run trains window-open-v3, one of the paper's Table 2 tasks: ours beside its values
    assert "| window-open-v3 | Centralized | 1 | " in md and "/ 100.00 | n/a (1 seed) / 10.11 |" in md
    html = (report / "index.html").read_text()
    assert html.count("data:image/png;base64,") == len(list((report / "figures").glob("*.png")))
    assert "## Deviations from the paper" in (report / "index.md").read_text()
    assert "| F-DRL (ours) | F_phi vs trivial |" in md.split("## Representation health (`fdrl diagnose`)")[1]
    assert any((smoke_run / "tensorboard").rglob("events.out.tfevents.*"))


def test_rerun_of_a_finished_run_does_no_work_and_says_so(smoke_run, capsys):
    before = {p: p.stat().st_mtime_ns for p in smoke_run.rglob("*") if p.is_file()}
    rc = main(["run", "--preset", "smoke", "--out", str(smoke_run)])
    out = capsys.readouterr().out
    assert rc == 0
    assert "nothing to do" in out
    after = {p: p.stat().st_mtime_ns for p in smoke_run.rglob("*") if p.is_file()}
    assert after == before  # not one file written, the report included
