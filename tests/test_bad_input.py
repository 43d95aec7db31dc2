"""Bad input through the real ``fdrl`` command: one clear line, a non-zero exit, nothing damaged.

Every case asserts (1) exit status 2, (2) exactly one line on stderr, starting with ``error:``,
naming the problem and the fix, (3) no traceback (unless ``--debug``) and (4) that the files an
earlier command wrote are byte-identical afterwards (or, for a new ``--out``, that nothing was
created). The stage-level cases (missing/corrupt datasets, checkpoints) are in the same file and
run once the stage they go through exists.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fdrl.cli import main
from fdrl.errors import DataError
from fdrl.layout import RunLayout

REPO = Path(__file__).resolve().parents[1]
FDRL = Path(sys.executable).with_name("fdrl")
TASK = "reach-v3"
# A run small enough to collect in a few seconds (one client, 2 + 2 episodes of 60 steps; 120
# training transitions, so the representation batch is lowered to 32).
SMALL = ["--preset", "smoke", "--set", f"run.tasks={TASK}", "--set", "run.episode_steps=60",
         "--set", "representation.batch_size=32", "--set", "rl.total_steps=100", "--set", "rl.learning_starts=50",
         "--set", "rl.eval_every=100", "--set", "rl.checkpoint_every=100", "--set", "rl.batch_size=32",
         "--set", "run.torch_threads=1"]


def fdrl(capsys, *args: str) -> tuple[int, str, str]:
    """Run ``fdrl ARGS`` in-process; returns (exit status, stdout, stderr)."""
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def assert_one_line_error(rc: int, err: str, *needles: str) -> str:
    """Exit 2, stderr exactly one ``error:`` line holding every needle, no traceback."""
    assert rc == 2, err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("error: "), lines[0]
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def snapshot(root: Path) -> dict[str, str]:
    """sha256 of every file under ``root`` (relative path -> digest)."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def collected_run(tmp_path_factory) -> Path:
    """A run directory made by ``fdrl collect`` (through the CLI), never modified by the tests."""
    root = tmp_path_factory.mktemp("bad-input") / "run"
    assert main(["collect", *SMALL, "--out", str(root)]) == 0
    assert (root / "data" / TASK / "manifest.json").is_file()
    return root


@pytest.fixture
def run_copy(collected_run, tmp_path) -> Path:
    """A private copy of the collected run that a test may damage."""
    root = tmp_path / "run"
    shutil.copytree(collected_run, root)
    return root


# ----------------------------------------------------------------------------- config errors


CONFIG_CASES = [
    # (extra CLI arguments, text the one-line message must hold)
    (["--preset", "smok"], ["unknown preset 'smok'", "did you mean smoke?", "valid presets:"]),
    (["--preset", "smoke", "--set", "run.tasks=reach-v2"], ["unknown task 'reach-v2'", "did you mean reach-v3?"]),
    (["--preset", "smoke", "--set", "run.methods=fdrl,fedavgg"], ["unknown method 'fedavgg'", "did you mean fedavg?"]),
    (["--preset", "smoke", "--set", "rl.total_step=5"], ["unknown config key rl.total_step",
                                                         "did you mean rl.total_steps?"]),
    (["--preset", "smoke", "--set", "federation.round=5"], ["did you mean federation.rounds?"]),
    (["--preset", "smoke", "--set", "rl.total_steps=abc"], ["rl.total_steps must be an integer", "'abc'"]),
    (["--preset", "smoke", "--set", "federation.share_dynamics=maybe"], ["federation.share_dynamics must be true or "
                                                                         "false"]),
    (["--preset", "smoke", "--set", "rl.gamma=2"], ["rl.gamma = 2.0 is above its maximum 1.0"]),
    (["--preset", "smoke", "--set", "representation.learning_rate=-1"], ["representation.learning_rate",
                                                                         "below its minimum 0.0"]),
    (["--preset", "smoke", "--set", "run.device=gpu"], ["run.device = 'gpu' is not one of auto, cpu, cuda"]),
    (["--preset", "smoke", "--set", "rl.gamma"], ["is not key=value", "--set rl.total_steps=50000"]),
]


@pytest.mark.parametrize(("extra", "needles"), CONFIG_CASES, ids=[" ".join(c[0][-1:]) for c in CONFIG_CASES])
def test_config_error_is_one_line_and_creates_nothing(capsys, tmp_path, extra, needles):
    out = tmp_path / "new-run"
    rc, _, err = fdrl(capsys, "collect", *extra, "--out", out)
    assert_one_line_error(rc, err, *needles)
    assert not out.exists(), "a rejected config must not create the run directory"


def test_unknown_pretrain_method_is_rejected_before_any_work(capsys, tmp_path):
    out = tmp_path / "new-run"
    rc, _, err = fdrl(capsys, "pretrain", *SMALL, "--method", "fedav", "--out", out)
    assert_one_line_error(rc, err, "method 'fedav'", "fdrl, fedavg, centralized")
    assert not (out / "data").exists(), "nothing may be collected for a method that does not exist"


def test_unknown_train_method_is_rejected(capsys, run_copy):
    before = snapshot(run_copy)
    rc, _, err = fdrl(capsys, "train", "--method", "rawx", "--out", run_copy)
    assert_one_line_error(rc, err, "method 'rawx'", "did you mean raw?")
    assert snapshot(run_copy) == before


def test_bad_config_files(capsys, tmp_path):
    broken = tmp_path / "broken.toml"
    broken.write_text("[rl]\ntotal_steps = = 3\n")
    rc, _, err = fdrl(capsys, "collect", "--config", broken, "--out", tmp_path / "a")
    assert_one_line_error(rc, err, str(broken), "is not valid TOML", "fix the syntax")

    rc, _, err = fdrl(capsys, "collect", "--config", tmp_path / "absent.toml", "--out", tmp_path / "a")
    assert_one_line_error(rc, err, "absent.toml does not exist")

    unknown = tmp_path / "unknown.toml"
    unknown.write_text("[rl]\nlearning_rat = 0.1\n")
    rc, _, err = fdrl(capsys, "collect", "--config", unknown, "--out", tmp_path / "a")
    assert_one_line_error(rc, err, "unknown config key rl.learning_rat", "did you mean rl.learning_rate?")

    flat = tmp_path / "flat.toml"
    flat.write_text("rounds = 3\n")
    rc, _, err = fdrl(capsys, "collect", "--config", flat, "--out", tmp_path / "a")
    assert_one_line_error(rc, err, "top-level key rounds must be a [section] table")
    assert not (tmp_path / "a").exists()


def test_other_config_on_an_existing_run_dir_damages_nothing(capsys, run_copy):
    before = snapshot(run_copy)
    rc, _, err = fdrl(capsys, "collect", *SMALL, "--set", "rl.seeds=2", "--out", run_copy)
    assert_one_line_error(rc, err, "was created with a different config", "choose a new --out")
    assert snapshot(run_copy) == before


def test_rerun_without_options_reuses_the_run_config(capsys, run_copy):
    """Not an error: the same command again finds everything complete and changes nothing."""
    before = snapshot(run_copy)
    rc, out, _ = fdrl(capsys, "collect", "--out", run_copy)
    assert rc == 0 and "nothing to do" in out
    assert snapshot(run_copy) == before


def test_corrupt_run_config(capsys, run_copy):
    (run_copy / "config.toml").write_text("[run\n")
    rc, _, err = fdrl(capsys, "collect", "--out", run_copy)
    assert_one_line_error(rc, err, "config.toml is not valid TOML")


# ----------------------------------------------------------------------------- missing run directory


def test_report_on_missing_run_directory(capsys, tmp_path):
    rc, _, err = fdrl(capsys, "report", tmp_path / "nowhere")
    assert_one_line_error(rc, err, "nowhere is not a run directory", "fdrl run")
    assert not (tmp_path / "nowhere").exists()


def test_train_on_missing_run_directory(capsys, tmp_path):
    """A mistyped --out must not start a default (paper-sized) run in a new directory."""
    rc, _, err = fdrl(capsys, "train", "--out", tmp_path / "nowhere")
    assert_one_line_error(rc, err, "nowhere is not a run directory")
    assert not (tmp_path / "nowhere").exists()


# ----------------------------------------------------------------------------- datasets


def _truncate(path: Path, keep: int) -> None:
    path.write_bytes(path.read_bytes()[:keep])


def _flip(path: Path, fraction: float) -> None:
    """Invert 16 bytes in the middle of a file: the kind of damage that still parses."""
    data = bytearray(path.read_bytes())
    at = int(len(data) * fraction)
    data[at:at + 16] = bytes(b ^ 0xFF for b in data[at:at + 16])
    path.write_bytes(bytes(data))


DATASET_DAMAGE = {
    "truncated-arrow": lambda d: _truncate(d / "train" / "0" / "part-0.arrow", 1000),
    "empty-arrow": lambda d: _truncate(d / "train" / "0" / "part-0.arrow", 0),
    "garbage-arrow": lambda d: (d / "train" / "1" / "part-0.arrow").write_bytes(os.urandom(4096)),
    "flipped-bytes-0.7": lambda d: _flip(d / "train" / "0" / "part-0.arrow", 0.7),
    "flipped-bytes-0.98": lambda d: _flip(d / "validation" / "0" / "part-0.arrow", 0.98),
    "truncated-minari-metadata": lambda d: _truncate(d / "train" / "metadata.json", 50),
    "episode-missing": lambda d: shutil.rmtree(d / "train" / "1"),
    "split-missing": lambda d: shutil.rmtree(d / "validation"),
    "truncated-manifest": lambda d: _truncate(d / "manifest.json", 40),
}


@pytest.mark.parametrize("damage", sorted(DATASET_DAMAGE))
def test_damaged_dataset_is_a_one_line_data_error(run_copy, damage):
    """Each kind of damage is found on load (byte flips too: the manifest keeps a sha256 per file)."""
    from fdrl.data import load_client_data

    directory = run_copy / "data" / TASK
    DATASET_DAMAGE[damage](directory)
    with pytest.raises(DataError) as info:
        load_client_data(directory, TASK)
    message = str(info.value)
    assert "\n" not in message
    assert str(directory) in message and "delete" in message


@pytest.mark.parametrize("damage", ["truncated-arrow", "flipped-bytes-0.7", "split-missing"])
def test_pretrain_on_damaged_dataset_stops_with_one_line_and_writes_nothing(capsys, run_copy, damage):
    directory = run_copy / "data" / TASK
    DATASET_DAMAGE[damage](directory)
    before = snapshot(run_copy)
    rc, _, err = fdrl(capsys, "pretrain", "--out", run_copy)
    assert_one_line_error(rc, err, str(directory), "delete", "fdrl collect")
    assert snapshot(run_copy) == before, "a failed pretraining must leave the run directory as it was"


def test_pretrain_on_missing_dataset_collects_it(capsys, run_copy):
    """Not an error: a dataset that was never completed (no manifest) is collected again, the rest kept."""
    shutil.rmtree(run_copy / "data" / TASK)
    config_before = (run_copy / "config.toml").read_bytes()
    rc, _, err = fdrl(capsys, "collect", "--out", run_copy)
    assert rc == 0, err
    assert (run_copy / "data" / TASK / "manifest.json").is_file()
    assert (run_copy / "config.toml").read_bytes() == config_before


def write_minari_split(destination: Path, obs_dim: int, action_dim: int, episodes: int = 2, steps: int = 5) -> None:
    """A real Minari (arrow) dataset with the given observation and action sizes."""
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    rng = np.random.default_rng(0)
    buffers = [EpisodeBuffer(id=k, observations=list(rng.normal(size=(steps + 1, obs_dim))),
                             actions=list(rng.uniform(-1, 1, (steps, action_dim)).astype(np.float32)),
                             rewards=list(rng.normal(size=steps)), terminations=[False] * steps,
                             truncations=[False] * (steps - 1) + [True])
               for k in range(episodes)]
    staging = destination.parent / f".{destination.name}-minari"
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(staging.absolute())
    try:
        minari.create_dataset_from_buffers(
            dataset_id="test/shape-v0", buffer=buffers, data_format="arrow",
            observation_space=gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float64),
            action_space=gym.spaces.Box(-1.0, 1.0, (action_dim,), np.float32))
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old
    shutil.rmtree(destination)
    shutil.move(staging / "test" / "shape-v0" / "data", destination)
    shutil.rmtree(staging)


def replace_with_wrong_shape(directory: Path, obs_dim: int, action_dim: int) -> None:
    """Swap the train split for a valid Minari dataset of other sizes, with a consistent manifest."""
    from fdrl.data import file_digests
    from fdrl.io import read_json, write_json

    manifest = read_json(directory / "manifest.json")
    write_minari_split(directory / "train", obs_dim, action_dim, episodes=len(manifest["splits"]["train"]["episodes"]))
    manifest["sha256"] = file_digests(directory)
    write_json(directory / "manifest.json", manifest)


@pytest.mark.parametrize(("obs_dim", "action_dim"), [(38, 4), (39, 3)])
def test_dataset_with_wrong_shape_names_the_shapes(capsys, run_copy, obs_dim, action_dim):
    directory = run_copy / "data" / TASK
    replace_with_wrong_shape(directory, obs_dim, action_dim)
    before = snapshot(run_copy)
    rc, _, err = fdrl(capsys, "pretrain", "--out", run_copy)
    line = assert_one_line_error(rc, err, str(directory / "train"), f"{TASK} needs (39,) and (4,)", "delete")
    assert f"({obs_dim},)" in line and f"({action_dim},)" in line
    assert snapshot(run_copy) == before


# ----------------------------------------------------------------------------- encoder files and checkpoints


@pytest.fixture(scope="module")
def pretrained_run(collected_run, tmp_path_factory) -> Path:
    """The collected run after ``fdrl pretrain`` (fdrl method) and a short ``fdrl train --method raw``."""
    root = tmp_path_factory.mktemp("pretrained") / "run"
    shutil.copytree(collected_run, root)
    assert main(["pretrain", "--out", str(root)]) == 0
    assert main(["train", "--method", "raw", "--out", str(root)]) == 0
    return root


def _rewrite_encoder(path: Path, change) -> None:
    from fdrl.io import load_metadata, load_tensors, save_tensors

    tensors = load_tensors(path)
    change(tensors)
    save_tensors(path, tensors, load_metadata(path))


def _torch_pickle(path: Path) -> None:
    import torch

    torch.save({"encoder.net.0.weight": torch.ones(2)}, path)  # a pickle archive: must be refused, not loaded


ENCODER_DAMAGE = {
    "truncated": (lambda p: _truncate(p, p.stat().st_size - 200), "is truncated or corrupt"),
    "torch-pickle": (_torch_pickle, "is truncated or corrupt"),
    "nan-weights": (lambda p: _rewrite_encoder(p, lambda t: t["encoder.net.0.weight"].fill_(float("nan"))),
                    "holds NaN or inf values"),
    "38-d-input": (lambda p: _rewrite_encoder(p, lambda t: t.update(
        {"encoder.net.0.weight": t["encoder.net.0.weight"][:, :38].contiguous()})), "does not match the encoder"),
}


@pytest.mark.parametrize("damage", sorted(ENCODER_DAMAGE))
def test_train_with_damaged_encoder_stops_with_one_line(capsys, pretrained_run, tmp_path, damage):
    root = tmp_path / "run"
    shutil.copytree(pretrained_run, root)
    encoder = RunLayout(root).encoder("fdrl", TASK, 0)
    change, needle = ENCODER_DAMAGE[damage]
    change(encoder)
    before = snapshot(root)
    rc, _, err = fdrl(capsys, "train", "--method", "fdrl", "--out", root)
    assert_one_line_error(rc, err, str(encoder), needle, "rerun")
    assert snapshot(root) == before


def test_deleted_encoder_is_rewritten_identically_without_redoing_rounds(capsys, pretrained_run, tmp_path):
    root = tmp_path / "run"
    shutil.copytree(pretrained_run, root)
    encoder = RunLayout(root).encoder("fdrl", TASK, 0)
    original = encoder.read_bytes()
    rounds = {p: p.stat().st_mtime_ns for p in RunLayout(root).rounds("fdrl", 0).glob("*.json")}
    encoder.unlink()
    rc, _, err = fdrl(capsys, "train", "--method", "fdrl", "--set", "rl.total_steps=1", "--out", root)
    assert_one_line_error(rc, err, "different config")  # (options on an existing run dir are refused)
    rc, _, err = fdrl(capsys, "train", "--method", "fdrl", "--out", root)
    assert_one_line_error(rc, err, str(encoder), "does not exist", "fdrl pretrain --method fdrl")
    rc, _, err = fdrl(capsys, "pretrain", "--out", root)
    assert rc == 0, err
    assert encoder.read_bytes() == original
    assert rounds and all(p.stat().st_mtime_ns == mtime for p, mtime in rounds.items())


def test_corrupt_results_csv_is_named_by_report_and_rewritten_by_train(capsys, pretrained_run, tmp_path):
    """The fix the report's message gives really works: delete the file, rerun train, nothing retrained."""
    root = tmp_path / "run"
    shutil.copytree(pretrained_run, root)
    results = root / "rl" / "raw" / TASK / "seed0" / "results.csv"
    original = results.read_bytes()
    checkpoint = root / "rl" / "raw" / "checkpoint.safetensors"
    mtime = checkpoint.stat().st_mtime_ns
    _truncate(results, 40)
    rc, _, err = fdrl(capsys, "report", root)
    assert_one_line_error(rc, err, str(results), "malformed", "delete it and rerun `fdrl train`")
    results.unlink()
    rc, _, err = fdrl(capsys, "train", "--method", "raw", "--out", root)
    assert rc == 0, err
    assert results.read_bytes() == original and checkpoint.stat().st_mtime_ns == mtime


RL_CHECKPOINT_DAMAGE = {
    "truncated": (lambda p, root: _truncate(p, p.stat().st_size // 2), "is truncated or corrupt"),
    "flipped-header": (lambda p, root: _flip(p, 0.0), "is truncated or corrupt"),
    "other-agents": (lambda p, root: _rewrite_checkpoint_agents(p), "belongs to other agents"),
}


def _rewrite_checkpoint_agents(path: Path) -> None:
    """The checkpoint of a run with another seed: valid file, wrong agents."""
    import json

    from fdrl.io import load_tensors, save_tensors
    from fdrl.rl.train import checkpoint_state

    state = checkpoint_state(path)
    state["agents"][0][3] += 1
    save_tensors(path, load_tensors(path), {"state": json.dumps(state)})


@pytest.mark.parametrize("damage", sorted(RL_CHECKPOINT_DAMAGE))
def test_resume_from_damaged_rl_checkpoint_stops_with_one_line(capsys, pretrained_run, tmp_path, damage):
    root = tmp_path / "run"
    shutil.copytree(pretrained_run, root)
    (root / "stages" / "train-raw.done").unlink()  # as if the run had been killed after its last checkpoint
    checkpoint = root / "rl" / "raw" / "checkpoint.safetensors"
    change, needle = RL_CHECKPOINT_DAMAGE[damage]
    change(checkpoint, root)
    before = snapshot(root)
    rc, _, err = fdrl(capsys, "train", "--method", "raw", "--out", root)
    assert_one_line_error(rc, err, str(checkpoint), needle, "delete")
    assert snapshot(root) == before


# ----------------------------------------------------------------------------- the real entry point


def test_real_command_exit_status_and_debug_traceback(tmp_path):
    env = {**os.environ, "COLUMNS": "60"}  # a narrow terminal must not wrap the message
    result = subprocess.run([str(FDRL), "collect", "--preset", "smok", "--out", str(tmp_path / "r")],
                            capture_output=True, text=True, env=env, timeout=120)
    assert result.returncode == 2
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: unknown preset 'smok'"), result.stderr
    assert "Traceback" not in result.stderr

    result = subprocess.run([str(FDRL), "--debug", "collect", "--preset", "smok", "--out", str(tmp_path / "r")],
                            capture_output=True, text=True, env=env, timeout=120)
    assert result.returncode != 0
    assert "Traceback" in result.stderr and "ConfigError" in result.stderr
