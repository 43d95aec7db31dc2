"""`fdrl diagnose`: each metric on hand-computed cases, a known linear encoder through the real file format, a
tiny real run directory end to end (its numbers against the pretraining's own final-fit records, collected data
against the run's), the committed mini study, and the one-line errors."""

import csv
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from fdrl import pipeline
from fdrl.cli import main
from fdrl.config import RepresentationSection, load_config
from fdrl.data import load_client_data
from fdrl.diagnose import metrics, run_dir, verdicts
from fdrl.diagnose.files import FILES, SUMMARY_COLUMNS
from fdrl.diagnose.loading import load_embeddings
from fdrl.envs import ACTION_DIM, OBS_DIM
from fdrl.evaluation import report
from fdrl.io import read_json
from fdrl.layout import RunLayout
from fdrl.representation.local_training import derangement
from tests.representation_reference import DynamicsModule, StateEncoder, save_modules

REPO = Path(__file__).resolve().parents[1]
LN2 = math.log(2)


def t(rows):
    return torch.tensor(rows, dtype=torch.float32)


# ----------------------------------------------------------------------------- metrics, by hand


def test_input_scale_is_the_ratio_of_mean_norms():
    out = metrics.input_scale(t([[3, 4], [0, 1]]), t([[6, 8], [0, 2]]), t([[0, 3], [0, 3]]))
    assert out["state_norm"] == pytest.approx(3.0) and out["z_norm"] == pytest.approx(6.0)
    assert out["z_scale"] == pytest.approx(2.0) and out["z_sa_scale"] == pytest.approx(1.0)


def test_within_task_spread_per_dimension_std_and_offset():
    # dim 0: 0, 2 (mean 1, unbiased var 2); dim 1: 5, 5 (var 0); mean z = (1, 5)
    out = metrics.within_task_spread(t([[0, 5], [2, 5]]))
    assert out["z_std"] == pytest.approx(math.sqrt(2) / 2)
    assert out["z_spread"] == pytest.approx(math.sqrt(2) / math.sqrt(26))


def test_dynamics_ratio_against_not_moving():
    out = metrics.dynamics_ratio(z=t([[0, 0]]), z_pred=t([[1, 0]]), z_next=t([[2, 0]]))
    assert (out["mse"], out["trivial_mse"], out["mse_ratio"]) == pytest.approx((1.0, 4.0, 0.25))


def test_chance_values():
    assert metrics.wrong_action_chance("paper") == pytest.approx(LN2)
    assert metrics.wrong_action_chance("paper", eps=1e-6) == pytest.approx(-math.log(0.5 + 1e-6))
    assert metrics.wrong_action_chance("infonce", 4) == pytest.approx(math.log(5))
    with pytest.raises(ValueError):
        metrics.wrong_action_chance("other")


def test_wrong_action_loss_ties_and_accuracy_by_hand():
    z_next = t([[1, 0], [1, 0]])
    z_pred = t([[1, 0], [1, 0]])  # cos 1 with z'
    wrong = t([[[0, 1], [1, 0]]])  # row 0: cos 0 (margin 1); row 1: the same prediction (a tie)
    out = metrics.wrong_action_heldout(z_pred, wrong, z_next, "paper", temperature=1.0, eps=0.0)
    assert out["loss"] == pytest.approx((math.log(1 + math.exp(-1)) + LN2) / 2)
    assert out["ties"] == 0.5 and out["accuracy"] == 1.0
    # F_phi ignoring the action: every pair tied, the loss at chance, no untied accuracy
    same = metrics.wrong_action_heldout(z_pred, z_pred[None], z_next, "paper", 0.1, 0.0)
    assert same["loss"] == pytest.approx(LN2) and same["ties"] == 1.0 and math.isnan(same["accuracy"])
    # InfoNCE over K = 2 wrong actions, both at cosine 0: -log(e / (e + 2))
    two = t([[[0, 1]], [[0, -1]]])
    nce = metrics.wrong_action_heldout(t([[1, 0]]), two, t([[1, 0]]), "infonce", 1.0, 0.0)
    assert nce["loss"] == pytest.approx(math.log(1 + 2 / math.e)) and nce["ties"] == 0.0
    assert metrics.wrong_action_heldout(t([[1, 0]]), t([[[1, 0]], [[1, 0]]]), t([[1, 0]]), "infonce", 0.1,
                                        0.0)["loss"] == pytest.approx(math.log(3))
    # the displacement form compares moves from z(s): z' - z = (1, 0), prediction's move (1, 0), wrong's (0, 1)
    disp = metrics.wrong_action_heldout(t([[6, 5]]), t([[[5, 6]]]), t([[6, 5]]), "paper", 1.0, 0.0, origin=t([[5, 5]]))
    assert disp["loss"] == pytest.approx(math.log(1 + math.exp(-1)))


def test_chance_since_is_the_start_of_the_last_run_at_chance():
    rounds = [1, 2, 3, 4, 5]
    assert metrics.chance_since(rounds, [0.60, LN2, 0.70, LN2 - 5e-5, LN2], LN2, 1e-4) == 4
    assert metrics.chance_since(rounds, [LN2, LN2, math.nan, LN2, LN2], LN2, 1e-4) == 1
    assert metrics.chance_since(rounds, [LN2, LN2, LN2, LN2, 0.5], LN2, 1e-4) is None


def test_encoder_differences_by_hand():
    a, b, c = ({"w": t([1, 2])}, {"w": t([1, 2])}, {"w": t([1, 4])})
    out = metrics.encoder_differences([a, b, c])
    assert [d["max_abs_diff"] for d in out] == [2.0, 2.0, 2.0]
    assert [d["identical"] for d in out] == [1.0, 1.0, 0.0]
    # mean (1, 8/3): a is (0, -2/3) from it
    assert out[0]["relative_distance"] == pytest.approx((2 / 3) / math.sqrt(1 + 64 / 9))
    alone = metrics.encoder_differences([a])[0]
    assert math.isnan(alone["max_abs_diff"]) and alone["identical"] == 0.0
    # byte identity, not value equality: -0.0 and 0.0 differ in their bytes
    assert metrics.parameter_digest({"w": t([0.0])}) != metrics.parameter_digest({"w": t([-0.0])})


def test_verdicts_say_what_and_why():
    v = verdicts.wrong_action_verdict(LN2 + 2e-5, LN2, "ln 2", since=9, last_round=100)
    assert (v.ok, v.text) == (False, "eq 7 inactive: loss = ln 2 ± 1e-4 since round 9") and "1e-4" in v.threshold
    assert verdicts.wrong_action_verdict(0.4, LN2, "ln 2", None, 100).ok is True
    weak = verdicts.wrong_action_verdict(0.6, LN2, "ln 2", None, 100, train_last=0.59)
    assert not weak.ok and weak.text.startswith("eq 7 weak") and "0.59 at round 100" in weak.text
    assert verdicts.wrong_action_verdict(0.9, LN2, "ln 2", None, None).text.startswith("eq 7 above chance")
    assert verdicts.scale_verdict(1.0, 1.9).ok and not verdicts.scale_verdict(190.0, 190.0).ok
    assert verdicts.scale_verdict(0.1, 1.0).text.startswith("z(s) below")
    assert verdicts.dynamics_verdict(0.99).ok and not verdicts.dynamics_verdict(1.0).ok
    assert not verdicts.spread_verdict(0.05, 0.5).ok and not verdicts.spread_verdict(2.0, 0.05).ok
    assert verdicts.ties_verdict(0.005, 0.7).ok and not verdicts.ties_verdict(0.25, 0.6).ok
    assert verdicts.encoders_verdict("fdrl", 7, 7, 0.0, 1.0).text.startswith("all 7 clients' encoders byte-identical")
    assert verdicts.encoders_verdict("fdrl", 7, 1, 0.2, 0.5).ok
    assert verdicts.encoders_verdict("centralized", 7, 7, 0.0, 1.0).ok is None
    assert verdicts.weights_verdict("fdrl", 7, 7.0, 6.9).ok is False
    assert verdicts.weights_verdict("fedavg", 7, 7.0, 7.0).ok is None
    assert verdicts.weights_verdict("fdrl", 7, 6.3, 5.5).ok is True
    # every threshold constant has its reason, and every reason its constant
    assert all(hasattr(verdicts, name) for name in verdicts.THRESHOLDS)


# ----------------------------------------------------------------------------- a known linear encoder


def test_a_known_linear_encoder_through_the_encoder_file(tmp_path):
    """E(s) = 3 s[:2] + (0, 4), F(z, a) = z + a[:2] written as an encoder file: load_embeddings computes them."""
    encoder, dynamics = StateEncoder(OBS_DIM, [], 2), DynamicsModule(2, ACTION_DIM, [])
    with torch.no_grad():
        encoder.net[0].weight.zero_()
        encoder.net[0].weight[0, 0] = encoder.net[0].weight[1, 1] = 3.0
        encoder.net[0].bias.copy_(t([0, 4]))
        dynamics.net[0].weight.zero_()
        for i in range(2):
            dynamics.net[0].weight[i, i] = dynamics.net[0].weight[i, 2 + i] = 1.0
        dynamics.net[0].bias.zero_()
    layout = RunLayout(tmp_path)
    save_modules(layout.encoder("fdrl", "reach-v3", 0), encoder, dynamics)
    pair = load_embeddings(layout, "fdrl", 0, "reach-v3")
    s = torch.zeros(2, OBS_DIM)
    s[0, 0], s[1, 1] = 1.0, 1.0
    z = pair.z(s)
    assert torch.equal(z, t([[3, 4], [0, 7]]))
    a = torch.zeros(2, ACTION_DIM)
    a[:, 0] = 1.0
    assert torch.equal(pair.z_sa(z, a), t([[4, 4], [1, 7]]))
    scale = metrics.input_scale(s, z, pair.z_sa(z, a))
    assert scale["z_scale"] == pytest.approx(6.0)  # (5 + 7) / 2 over ||s|| = 1
    assert set(pair.encoder_params) == {"encoder.net.0.weight", "encoder.net.0.bias", "encoder.obs_mean",
                                        "encoder.obs_std"}


def test_infonce_form_of_an_action_blind_dynamics_sits_at_ln_k_plus_1(tmp_path, small_datasets):
    """F_phi that ignores the action, K = 3 wrong actions: every cosine tied, InfoNCE at ln 4 (eq 7 at ln 2)."""
    layout, _ = small_datasets
    encoder, dynamics = StateEncoder(OBS_DIM, [8], 4), DynamicsModule(4, ACTION_DIM, [8])
    with torch.no_grad():
        dynamics.net[0].weight[:, 4:] = 0.0  # the action columns of [z, a]
    save_modules(RunLayout(tmp_path).encoder("fdrl", "reach-v3", 0), encoder, dynamics)
    pair = load_embeddings(RunLayout(tmp_path), "fdrl", 0, "reach-v3")
    split = load_client_data(layout.dataset("reach-v3"), "reach-v3").validation
    rng = np.random.default_rng(0)
    wrong = np.stack([derangement(len(split), rng) for _ in range(3)])
    rep = RepresentationSection()
    nce = run_dir.client_numbers(pair, split, rep, wrong, "infonce")
    assert nce["wrong_action_loss"] == pytest.approx(math.log(4), abs=1e-6) and nce["wrong_action_ties"] == 1.0
    eq7 = run_dir.client_numbers(pair, split, rep, wrong[:1])
    assert eq7["wrong_action_loss"] == pytest.approx(metrics.wrong_action_chance("paper", eps=rep.contrastive_eps))
    assert eq7["state_norm"] > 0 and eq7["wrong_action_ties"] == 1.0


# ----------------------------------------------------------------------------- a tiny real run end to end


TINY = ["run.tasks=['reach-v3', 'drawer-close-v3']", "run.methods=['fdrl', 'centralized']", "rl.seeds=1",
        "representation.latent_dim=4", "representation.encoder_hidden=[8]", "representation.dynamics_hidden=[8]",
        "representation.compile='off'", "federation.embedded_workers=1"]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """The smoke preset at two tasks and tiny networks: collected and pretrained (fdrl, centralized), no RL."""
    out = tmp_path_factory.mktemp("diagnose") / "run"
    config = load_config("smoke", TINY)
    layout = pipeline.prepare_run_dir(config, out)
    pipeline.collect(config, layout)
    for method in ("fdrl", "centralized"):
        pipeline.pretrain_stage(config, layout, method)
    return config, layout


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_diagnose_a_run_directory_end_to_end(tiny_run, capsys):
    config, layout = tiny_run
    assert main(["diagnose", str(layout.root)]) == 0
    printed = capsys.readouterr().out
    assert "wrong-action loss" in printed and "diagnose.md" in printed
    for name in FILES.values():
        assert (layout.diagnose / name).stat().st_size > 0, name
    rows = _rows(layout.diagnose / FILES["clients"])
    assert [(r["method"], r["client"]) for r in rows] == [(m, t) for m in ("fdrl", "centralized")
                                                          for t in config.run.tasks]
    # the held-out numbers are the pretraining's own: F_phi's ratio as final_fit.json recorded it after the fit
    fits = read_json(layout.final_fit("fdrl"))["clients"]
    for r in rows[:2]:
        assert float(r["mse_ratio"]) == pytest.approx(fits[r["client"]]["after"]["val_mse_ratio"], rel=1e-4)
        assert int(r["rows"]) > 0 and float(r["wrong_action_chance"]) == pytest.approx(LN2, abs=1e-5)
    assert "on 2 of the 2 clients that have one." in (layout.diagnose / FILES["markdown"]).read_text()
    verdict_rows = _rows(layout.diagnose / FILES["verdicts"])
    encoders = {(v["method"], v["check"]): v for v in verdict_rows if v["client"] == "all"}
    # federation.global_mix = 1 (the paper's): every client exports the global encoder
    assert encoders[("fdrl", "client encoders")]["verdict"].startswith("all 2 clients' encoders byte-identical")
    assert encoders[("centralized", "client encoders")]["status"] == "n/a"
    seeds = _rows(layout.diagnose / FILES["seeds"])
    assert float(seeds[0]["effective_clients_last"]) == pytest.approx(
        read_json(layout.rounds("fdrl") / "round_0002.json")["effective_clients"])
    summary = _rows(layout.diagnose / FILES["summary"])
    assert set(summary[0]) == set(SUMMARY_COLUMNS) and len(summary) == 2 * 7
    # a second diagnosis computes the same numbers (deterministic wrong actions)
    before = (layout.diagnose / FILES["clients"]).read_text()
    pipeline.diagnose(config, layout)
    assert (layout.diagnose / FILES["clients"]).read_text() == before
    assert pipeline.diagnose_is_current(layout)
    # the run report shows the verdict summary, read from the written CSV
    assert report.DIAGNOSE_FILES[0] == FILES["summary"]
    pipeline.report(config, layout)
    md = (layout.report / "index.md").read_text()
    assert "## Representation health (`fdrl diagnose`)" in md and "| F-DRL (ours) | wrong-action loss |" in md


def test_without_datasets_it_collects_them_deterministically(tiny_run, tmp_path):
    """A run directory without data/ (a committed study): the held-out data is collected with the run's seed into
    the cache, and gives the numbers the run's own datasets gave."""
    config, layout = tiny_run
    if not (layout.diagnose / FILES["clients"]).is_file():
        pipeline.diagnose(config, layout)
    study = tmp_path / "study"
    shutil.copytree(layout.root, study, ignore=shutil.ignore_patterns("data", "diagnose", "stages"))
    assert main(["diagnose", str(study), "--out", str(tmp_path / "out"), "--data-cache", str(tmp_path / "cache")]) == 0
    assert any((tmp_path / "cache").glob("seed0-*/reach-v3/manifest.json"))
    assert not (study / "data").exists()
    numbers = [{k: v for k, v in r.items()} for r in _rows(tmp_path / "out" / FILES["clients"])]
    assert numbers == _rows(layout.diagnose / FILES["clients"])


def test_the_committed_mini_study(tmp_path):
    """A committed study tree (pretrain/ only, no data): diagnosed without writing into it."""
    assert main(["diagnose", str(REPO / "tests/data/mini_study"), "--out", str(tmp_path / "out"),
                 "--data-cache", str(tmp_path / "cache")]) == 0
    rows = _rows(tmp_path / "out" / FILES["clients"])
    assert {(r["method"], r["seed"]) for r in rows} == {("fdrl", "0"), ("fedavg", "0")}
    assert len(rows) == 6 and all(np.isfinite(float(r["z_scale"])) for r in rows)
    assert not (REPO / "tests/data/mini_study/diagnose").exists()


def test_one_line_errors(tmp_path, capsys):
    layout = pipeline.prepare_run_dir(load_config("smoke"), tmp_path / "fresh")
    assert main(["diagnose", str(layout.root)]) == 2
    err = capsys.readouterr().err.strip()
    assert "has no pretrained encoders" in err and "fdrl pretrain" in err and "Traceback" not in err
    assert main(["diagnose", str(tmp_path / "nothing")]) == 2
    assert "is not a run directory" in capsys.readouterr().err
