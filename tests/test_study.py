"""A study in chunks (``fdrl.study``): real tiny chunks, exported into a results tree, continued from it.

``tests/data/mini_study/`` is the exported tree of ``tests/data/mini_study.toml`` (its header says how it was
made); after a change to ``fdrl.evaluation.study_report`` regenerate its README with
``fdrl report tests/data/mini_study --study`` (and delete the figures it writes, they are not committed).
"""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest

from fdrl.chunks import Chunk, chunk_config, chunk_config_path, manifest_path, plan
from fdrl.cli import main
from fdrl.config import load_config, set_value, to_toml
from fdrl.errors import ConfigError
from fdrl.evaluation.study_report import explained_ids, study_readme, write_study_readme
from fdrl.io import read_json, write_json
from fdrl.layout import RunLayout
from fdrl.pipeline import collect, prepare_run_dir, train_stage
from fdrl.rl.stage import make_agents
from fdrl.study import chunk_dir, chunk_progress, chunk_status, run_study, select

from .conftest import REPO

MINI = REPO / "tests" / "data" / "mini_study"
TINY = ["run.tasks=reach-v3,drawer-close-v3", "run.episode_steps=50", "collect.random_episodes=2",
        "collect.expert_episodes=2", "representation.latent_dim=2", "representation.encoder_hidden=[4]",
        "representation.dynamics_hidden=[4]", "representation.local_epochs=1", "representation.fingerprint_batches=2",
        "representation.compile=off", "representation.batch_size=32",
        "representation.fingerprint_batch_size=16", "federation.rounds=2", "federation.embedded_workers=1",
        "rl.tasks=reach-v3,drawer-close-v3", "rl.total_steps=200", "rl.learning_starts=50", "rl.eval_every=100",
        "rl.eval_episodes=1", "rl.seeds=1", "rl.checkpoint_every=200", "rl.batch_size=32", "rl.hidden=16,16"]


def tiny(methods: str, *more: str):
    return load_config("smoke", [*TINY, f"run.methods={methods}", *more])


def test_table2_preset_is_the_study_protocol():
    config = load_config("table2")
    assert config.rl.tasks == ["drawer-open-v3", "window-open-v3"] and len(config.run.tasks) == 7
    assert (config.federation.rounds, config.representation.local_epochs, config.rl.seeds) == (100, 20, 3)
    assert (config.rl.total_steps, config.rl.eval_every, config.rl.eval_episodes) == (200_000, 5_000, 10)
    assert config.federation.pretrain_per_seed
    ids = [c.id for c in plan(config)]
    assert ids[:3] == ["pretrain/centralized", "pretrain/fedavg", "pretrain/fdrl"]
    assert len(ids) == 3 + 5 * 2 and "train/raw/window-open-v3" in ids and "pretrain/local" not in ids
    assert Chunk("fdrl", "drawer-open-v3").depends == ("pretrain/fdrl",) and Chunk("raw", "reach-v3").depends == ()
    assert [c.id for c in select(plan(config), ["train/*/drawer-open-v3"])][:2] == [
        "train/local/drawer-open-v3", "train/raw/drawer-open-v3"]
    with pytest.raises(ConfigError, match="did you mean pretrain/fdrl"):
        select(plan(config), ["pretrain/fdr"])


def test_mini_study_readme_regenerates_exactly(tmp_path, capsys):
    results = tmp_path / "mini_study"
    shutil.copytree(MINI, results, ignore=shutil.ignore_patterns("figures"))
    committed = (MINI / "README.md").read_text()
    assert study_readme(results) == committed  # from the committed files alone: no time of generation in it
    assert main(["report", str(results), "--study"]) == 0
    assert (results / "README.md").read_text() == committed
    assert (results / "figures" / "learning_curves.png").stat().st_size > 0
    assert (results / "figures" / "aggregation_weights.png").stat().st_size > 0
    assert "| `train/fdrl/drawer-open-v3` | committed |" in committed and "**unexplained**" in committed
    assert "### F-DRL against FedAvg: beyond seed noise?" in committed and "| window-open-v3 | 2 / 2 |" in committed

    # an explanation written by a person: included verbatim, its cell no longer unexplained, never overwritten
    cell = "drawer-open-v3/fdrl/final_success"
    text = f"- `{cell}`: 400 steps instead of 200k: nothing is learnt yet.\n"
    (results / "explanations.md").write_text(text)
    readme = write_study_readme(results).read_text()
    assert explained_ids(text) == {cell} and text.strip() in readme
    assert f"- `{cell}`: " in readme and f"`{cell}`: F-DRL (ours) on drawer-open-v3, final_success: ours 0.00, " \
        "paper 98.65 — explained below" in readme
    assert (results / "explanations.md").read_text() == text

    # a committed tree keeps only small outputs, never resume state
    files = [p for p in MINI.rglob("*") if p.is_file() and "figures" not in p.relative_to(MINI).parts]
    names = [p.relative_to(MINI).as_posix() for p in files]  # (figures/ is regenerated, not committed)
    assert not [n for n in names if n.endswith((".npz", "checkpoint.safetensors")) or "/clients/" in n
                or n.startswith("data/")]
    assert sum(p.stat().st_size for p in files) < 100_000


def test_a_chunk_run_with_other_execution_keys_is_the_study_and_one_with_other_result_keys_is_not(tmp_path):
    """A chunk's manifest names the config bytes of the version that ran it; a later version adds keys (e.g.
    rl.env_workers), so the report compares the chunk's committed config.toml on the keys that change results."""
    results = tmp_path / "mini_study"
    shutil.copytree(MINI, results, ignore=shutil.ignore_patterns("figures"))
    chunk = Chunk("fdrl", "drawer-open-v3")
    manifest = read_json(manifest_path(results, chunk))
    write_json(manifest_path(results, chunk), {**manifest, "study_config_sha256": "0" * 64})  # another version's
    row = f"| `{chunk.id}` |"
    assert f"{row} committed, **other study config** (rerun it) |" in study_readme(results)  # nothing to compare

    study = load_config(file=results / "config.toml")
    ran_with = chunk_config_path(results, chunk)
    ran_with.write_text(to_toml(chunk_config(study, chunk)))
    assert f"{row} committed |" in study_readme(results)
    for key, value, same in [("rl.env_workers", 3, True), ("run.torch_threads", 2, True),
                             ("rl.exploration_noise", 0.3, False), ("federation.rounds", 3, False)]:
        changed = chunk_config(study, chunk)
        set_value(changed, key, value)
        ran_with.write_text(to_toml(changed))
        expected = "committed" if same else f"committed, **other study config**: {key} (rerun it)"
        assert f"{row} {expected} |" in study_readme(results), key


def test_continuing_runs_only_the_chunks_not_committed(tmp_path, capsys):
    """Export two chunks (through the CLI, committing each), delete one's manifest, continue on a fresh work dir
    (another machine with the committed tree): only that chunk runs, and it gives the same bytes."""
    repo = tmp_path / "repo"
    results = repo / "results" / "mini"
    results.mkdir(parents=True)
    for args in (["init", "-q"], ["config", "user.email", "t@example.org"], ["config", "user.name", "t"]):
        subprocess.run(["git", "-C", str(repo), *args], check=True)
    config = tiny("raw")
    config_file = tmp_path / "study.toml"
    from fdrl.config import to_toml

    config_file.write_text(to_toml(config))
    out = tmp_path / "work"
    cli = ["study", "--config", str(config_file), "--out", str(out), "--results", str(results)]
    assert main([*cli, "--commit"]) == 0
    log = subprocess.run(["git", "-C", str(repo), "log", "--format=%s"], capture_output=True, text=True).stdout
    assert log.split("\n")[:2] == ["study: chunk train/raw/drawer-close-v3", "study: chunk train/raw/reach-v3"]
    first, second = plan(config)
    assert [chunk_status(out, results, c) for c in (first, second)] == ["committed", "committed"]
    old = read_json(manifest_path(results, second))
    assert old["git"]["commit"] and old["wall_s"] > 0 and old["cpu_s"] > 0 and old["machine"]["cpu_count"] >= 1
    assert set(old["files"]) == {"rl/raw/drawer-close-v3/seed0/results.csv"}
    assert old["versions"]["torch"] and old["study_config_sha256"] != old["config_sha256"]
    first_manifest = manifest_path(results, first).read_bytes()

    manifest_path(results, second).unlink()
    (results / "rl" / "raw" / "drawer-close-v3" / "seed0" / "results.csv").unlink()
    capsys.readouterr()
    assert main([*cli, "--list"]) == 0
    listed = capsys.readouterr().out
    assert "│ train/raw/drawer-close-v3 │ started " in listed  # its run dir is here, not committed
    assert "step 200 of 200" in listed
    assert chunk_progress(out, config, second) == "step 200 of 200 (checkpoint 200)"  # the final checkpoint
    assert chunk_status(tmp_path / "other-machine", results, second) == "to run"
    assert chunk_progress(tmp_path / "other-machine", config, second) == ""
    outcomes = run_study(config, tmp_path / "other-machine", results)
    assert [(o.chunk.id, o.ran) for o in outcomes] == [(first.id, False), (second.id, True)]
    assert outcomes[0].reason == "committed"
    new = read_json(manifest_path(results, second))
    assert new["files"] == old["files"]  # bit-identical results.csv from a fresh run directory
    assert manifest_path(results, first).read_bytes() == first_manifest
    assert run_study(config, tmp_path / "other-machine", results)[1].ran is False  # nothing left to do


def test_train_chunk_uses_the_committed_pretraining(tmp_path):
    """A pretrained method's train chunk waits for its pretraining, then runs on a machine that has only the
    committed tree (encoders copied from it, nothing from the pretraining's run directory)."""
    config = tiny("fdrl", "rl.tasks=drawer-close-v3", "federation.pretrain_per_seed=false")
    results = tmp_path / "results"
    skipped = run_study(config, tmp_path / "a", results, only=["train/*"])
    assert [(o.ran, o.reason) for o in skipped] == [(False, "waits for pretrain/fdrl (not committed yet)")]
    # an attempt killed after its collection: the rerun resumes in the chunk's run directory
    killed = chunk_dir(tmp_path / "a", Chunk("fdrl"))
    pretrain_config = chunk_config(config, Chunk("fdrl"))
    layout = prepare_run_dir(pretrain_config, killed)
    collect(pretrain_config, layout)
    write_json(killed / "study_attempts.json", ["2026-01-01T00:00:00+00:00"])
    collected = (layout.dataset("reach-v3") / "manifest.json").stat().st_mtime_ns
    assert chunk_status(tmp_path / "a", results, Chunk("fdrl")) == "started"
    assert chunk_progress(tmp_path / "a", config, Chunk("fdrl")) == "round 0 of 2"
    ran = run_study(config, tmp_path / "a", results, only=["pretrain/fdrl"])
    assert [o.ran for o in ran] == [True]
    assert (layout.dataset("reach-v3") / "manifest.json").stat().st_mtime_ns == collected  # not collected again
    manifest = read_json(manifest_path(results, Chunk("fdrl")))
    assert (manifest["attempts"], manifest["first_started_utc"]) == (2, "2026-01-01T00:00:00+00:00")
    names = {p.relative_to(results).as_posix() for p in results.rglob("*") if p.is_file()}
    assert {"pretrain/fdrl/seed0/encoders/reach-v3.safetensors", "pretrain/fdrl/seed0/rounds/round_0002.json",
            "chunks/pretrain/fdrl.json", "config.toml", "README.md"} <= names
    assert not [n for n in names if n.endswith(".npz") or "/clients/" in n or n.startswith("data/")]

    outcomes = run_study(config, tmp_path / "b", results)  # another machine: no pretraining run dir there
    assert [(o.chunk.id, o.ran) for o in outcomes] == [("pretrain/fdrl", False), ("train/fdrl/drawer-close-v3", True)]
    assert not (tmp_path / "b" / "chunks" / "pretrain").exists()
    assert (results / "rl" / "fdrl" / "drawer-close-v3" / "seed0" / "results.csv").is_file()
    assert "checkpoint" not in " ".join(p.name for p in results.rglob("*"))


def test_pretrain_chunk_exports_every_pretraining_seed(tmp_path):
    """Per-seed pretraining (pretrain/<method>/seed<k>/ for every RL seed) is exported seed by seed, and a train
    chunk's RL seed k then loads seed k's committed encoders."""
    config = tiny("fedavg", "rl.seeds=2", "federation.pretrain_per_seed=true")
    results = tmp_path / "results"
    run_study(config, tmp_path / "work", results, only=["pretrain/fedavg"])
    manifest = read_json(manifest_path(results, Chunk("fedavg")))
    assert manifest["pretrain_seeds"] == [0, 1]
    for seed in (0, 1):
        for task in ("reach-v3", "drawer-close-v3"):
            assert f"pretrain/fedavg/seed{seed}/encoders/{task}.safetensors" in manifest["files"]
    run_study(config, tmp_path / "fresh-work", results, only=["train/fedavg/reach-v3"])  # only the committed files
    for seed in (0, 1):
        assert (results / "rl" / "fedavg" / "reach-v3" / f"seed{seed}" / "results.csv").is_file()


def test_local_train_chunk_collects_its_task_dataset_and_equals_a_run_directory(tmp_path):
    """``local`` trains its representation on its task's offline dataset: its train chunk collects that dataset
    (and only it) in its own run directory, and its results equal those of one run directory with the same
    config (the same deterministic dataset, the same agent)."""
    config = tiny("local", "rl.tasks=drawer-close-v3")
    results = tmp_path / "results"
    outcomes = run_study(config, tmp_path / "work", results)
    assert [(o.chunk.id, o.ran) for o in outcomes] == [("train/local/drawer-close-v3", True)]
    chunk_layout = prepare_run_dir(chunk_config(config, outcomes[0].chunk), chunk_dir(tmp_path / "work",
                                                                                       outcomes[0].chunk))
    assert (chunk_layout.dataset("drawer-close-v3") / "manifest.json").is_file()
    assert not chunk_layout.dataset("reach-v3").exists()  # the other clients' data is not needed

    plain = prepare_run_dir(config, tmp_path / "plain")  # one run directory: every client's data, then train
    collect(config, plain)
    train_stage(config, plain, "local")
    exported = results / "rl" / "local" / "drawer-close-v3" / "seed0" / "results.csv"
    assert exported.read_text() == (plain.rl("local", "drawer-close-v3", 0) / "results.csv").read_text()
    assert len(exported.read_text().splitlines()) == 1 + 2  # header + the evaluations at 100 and 200 steps


ARMS_STUDY = """# a study with arms (tests/test_study.py)
[run]
tasks = ["reach-v3", "drawer-close-v3"]
episode_steps = 50
torch_threads = 1

[collect]
random_episodes = 2
expert_episodes = 2

[representation]
latent_dim = 2
encoder_hidden = [4]
dynamics_hidden = [4]
local_epochs = 1
fingerprint_batches = 2
compile = "off"
batch_size = 32
fingerprint_batch_size = 16

[federation]
rounds = 2
embedded_workers = 1

[rl]
tasks = ["reach-v3"]
total_steps = 200
learning_starts = 50
eval_every = 100
eval_episodes = 1
seeds = 2
checkpoint_every = 200
batch_size = 32
hidden = [16, 16]

[study]
seeds_per_chunk = SPLIT
alpha = 0.05
permutations = 99
power = "none at this size"

[[study.arms]]
name = "raw-paper"
method = "raw"
preset = "paper"
role = "TD3 as written"

[[study.arms]]
name = "raw-noisy"
method = "raw"
set = { "rl.exploration_noise" = 0.5 }

[[study.arms]]
name = "fedavg-mix"
method = "fedavg"
set = { "federation.global_mix" = 0.5 }

[[study.questions]]
title = "Does more exploration noise matter?"
arm = "raw-noisy"
against = ["raw-paper"]
"""


def arms_study(tmp_path, split: int = 0, text: str = ARMS_STUDY):
    from fdrl.study_arms import load_study

    path = tmp_path / "arms.toml"
    path.write_text(text.replace("SPLIT", str(split)))
    return path, load_study(file=path)


def test_a_study_of_arms_plans_chunks_per_arm_and_resolves_each_arms_config(tmp_path):
    from fdrl.study_arms import arm_config

    _, study = arms_study(tmp_path)
    assert [c.id for c in plan(study)] == ["pretrain/fedavg-mix", "train/raw-paper/reach-v3",
                                           "train/raw-noisy/reach-v3", "train/fedavg-mix/reach-v3"]
    assert study.config.run.methods == ["raw", "fedavg"]
    paper, noisy = arm_config(study, study.arm("raw-paper")), arm_config(study, study.arm("raw-noisy"))
    # the preset, then the shared sections, then the arm's keys
    assert paper.rl.actor_preactivation_penalty == 0.0 and noisy.rl.actor_preactivation_penalty == 0.1
    assert (paper.rl.total_steps, paper.run.episode_steps) == (200, 50)
    assert paper.run.tasks == ["reach-v3", "drawer-close-v3"]
    assert (noisy.rl.exploration_noise, paper.rl.exploration_noise) == (0.5, 0.2)
    chunk = plan(study)[3]
    assert chunk.depends == ("pretrain/fedavg-mix",) and chunk.method == "fedavg"
    cfg = chunk_config(study, chunk)
    assert cfg.federation.global_mix == 0.5 and cfg.run.methods == ["fedavg"] and cfg.rl.tasks == ["reach-v3"]

    # split seeds: one chunk per seed, each running its own global seed index (rl.first_seed)
    _, split = arms_study(tmp_path, split=1)
    ids = [c.id for c in plan(split)]
    assert ids[1:3] == ["train/raw-paper/reach-v3/seed0", "train/raw-paper/reach-v3/seed1"] and len(ids) == 7
    assert plan(split)[2].overrides() == {"run.methods": ["raw"], "rl.tasks": ["reach-v3"], "rl.first_seed": 1,
                                          "rl.seeds": 1}
    alone = chunk_config(split, plan(split)[2])
    assert (alone.rl.first_seed, alone.rl.seeds) == (1, 1)
    whole = arm_config(split, split.arm("raw-paper"))
    layout = RunLayout(tmp_path / "agents")
    assert make_agents(alone, layout, "raw") == make_agents(whole, layout, "raw")[1:]  # seed 1 is seed 1


@pytest.mark.parametrize(("change", "message"), [
    (('against = ["raw-paper"]', 'against = ["raw-pape"]'), "names arm 'raw-pape', which the study does not have"),
    (('name = "raw-noisy"', 'name = "raw-paper"'), "two arms are named alike"),
    (('set = { "rl.exploration_noise" = 0.5 }', 'set = { "rl.seeds" = 5 }'), "changes rl.seeds, which every arm"),
    (('method = "fedavg"', 'method = "fedavgg"'), "did you mean fedavg"),
    (('name = "raw-noisy"', 'name = "Raw Noisy"'), "must be lower-case"),
    (('seeds_per_chunk = SPLIT', 'seeds_per_chunks = SPLIT'), "unknown key(s) seeds_per_chunks"),
])
def test_bad_study_files_are_one_line_errors(tmp_path, change, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        arms_study(tmp_path, text=ARMS_STUDY.replace(*change))


def test_an_arms_study_runs_exports_under_the_arm_names_and_answers_its_question(tmp_path, capsys):
    path, study = arms_study(tmp_path)
    results = tmp_path / "results"
    outcomes = run_study(study, tmp_path / "work", results)
    assert [o.ran for o in outcomes] == [True] * 4
    names = {p.relative_to(results).as_posix() for p in results.rglob("*") if p.is_file()}
    for arm in ("raw-paper", "raw-noisy", "fedavg-mix"):
        assert {f"rl/{arm}/reach-v3/seed0/results.csv", f"rl/{arm}/reach-v3/seed1/results.csv"} <= names
    assert "pretrain/fedavg-mix/seed1/encoders/reach-v3.safetensors" in names and "study.toml" in names
    assert not [n for n in names if n.startswith(("rl/raw/", "rl/fedavg/", "pretrain/fedavg/"))]
    manifest = read_json(manifest_path(results, plan(study)[3]))
    assert manifest["arm"] == "fedavg-mix" and "rl/fedavg-mix/reach-v3/seed0/results.csv" in manifest["files"]
    # the chunk's own run directory keeps the method's names; its config is the arm's
    assert load_config(file=chunk_config_path(results, plan(study)[2])).rl.exploration_noise == 0.5

    readme = (results / "README.md").read_text()
    assert "| `train/fedavg-mix/reach-v3` | committed |" in readme and "# Study results" in readme
    assert "### Does more exploration noise matter?" in readme and "| reach-v3 | `raw-noisy` / `raw-paper` | 2 / 2 |" \
        in readme
    assert "cannot answer at 0.05 (smallest reachable p 0.33)" in readme  # 2 + 2 seeds: 6 splits
    assert "## Across tasks: IQM and performance profile" in readme and "| `fedavg-mix` | 2 x 1 |" in readme
    assert "### Arm `raw-paper` (raw, preset paper)" in readme and "Power (fixed before the run): none" in readme
    assert study_readme(results) == readme  # the same files give the same bytes
    # the same study continues (nothing left); another study file is refused on this tree
    assert [o.ran for o in run_study(study, tmp_path / "work2", results)] == [False] * 4
    _, other = arms_study(tmp_path, text=ARMS_STUDY.replace("0.5 }", "0.4 }"))
    with pytest.raises(ConfigError, match="holds another study"):
        run_study(other, tmp_path / "work", results)
    capsys.readouterr()
    assert main(["study", "--config", str(path), "--out", str(tmp_path / "work"), "--results", str(results),
                 "--list"]) == 0
    assert "train/raw-noisy/reach-v3" in capsys.readouterr().out


def test_a_placeholder_arm_refuses_to_load_until_filled_in(tmp_path):
    text = ARMS_STUDY.replace('role = "TD3 as written"', 'role = "TD3 as written"\nplaceholder = true')
    with pytest.raises(ConfigError, match="is a placeholder .*fill in its set"):
        arms_study(tmp_path, text=text)


@pytest.mark.parametrize("name", ["screening", "powered"])
def test_the_protocol_configs_are_fixed_and_load_only_once_their_placeholders_are_filled(name):
    import tomllib

    from fdrl.study_arms import load_study

    path = REPO / "configs" / f"{name}.toml"
    text = path.read_text()
    header = "\n".join(line for line in text.splitlines() if line.startswith("#"))
    for part in ("Arms", "Tasks", "Budget", "Rule", "tie", "Smallest detectable effect", "Predicted cost",
                 "episodes", "permutation test"):
        assert part.lower() in header.lower(), part
    spec = tomllib.loads(text)
    arms = {a["name"]: a for a in spec["study"]["arms"]}
    placeholders = [n for n, a in arms.items() if a.get("placeholder")]
    if name == "screening":
        assert spec["rl"]["tasks"] == ["drawer-close-v3", "reach-v3"]  # not Table 2's tasks
        assert (spec["rl"]["total_steps"], spec["rl"]["seeds"], spec["rl"]["eval_episodes"]) == (100_000, 5, 20)
        assert {"raw", "sale", "fdrl"} <= set(arms) and not placeholders  # filled: screening-selection-2026-12-22
        assert all(arms[n]["set"] for n in ("fdrl-plus-a", "fdrl-plus-b", "fdrl-plus-c"))
    else:
        assert spec["rl"]["tasks"] == ["drawer-open-v3", "window-open-v3"] and spec["rl"]["seeds"] >= 10
        assert spec["rl"]["eval_episodes"] >= 30 and spec["rl"]["eval_stop_at_success"] is True
        assert {arms[n]["preset"] for n in ("fdrl-paper", "fedavg-paper", "raw-paper")} == {"paper"}
        assert placeholders == ["fdrl-plus", "fedavg-plus"] and {"raw", "sale"} <= set(arms)
    if name == "screening":  # its placeholders are filled: it loads, and every arm's chunks are planned
        study = load_study(name)
        assert {c.name for c in plan(study)} == set(arms)
        return
    with pytest.raises(ConfigError, match="is a placeholder"):
        load_study(name)
