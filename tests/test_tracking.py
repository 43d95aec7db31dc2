"""``--track``: the Weights & Biases mirror holds exactly the TensorBoard scalars and the config (offline)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from fdrl.config import load_config, to_dict

SMOKE = ["--preset", "smoke", "--set", "run.tasks=reach-v3", "--set", "run.methods=raw,local",
         "--set", "run.episode_steps=50", "--set", "rl.total_steps=200", "--set", "rl.learning_starts=50",
         "--set", "rl.eval_every=100", "--set", "rl.checkpoint_every=200", "--set", "rl.parallel_methods=2"]
EXECUTORS = {"method-workers": [],  # rl.parallel_methods = 2: two worker processes of this machine
             "ray": ["--executor", "ray"]}  # one Ray task per method, on a local Ray started for the command


def _fdrl(args: list[str], env: dict[str, str], prelude: str = "") -> subprocess.CompletedProcess:
    code = f"import sys; {prelude}from fdrl.cli import main; sys.exit(main({args!r}))"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600,
                          env={**os.environ, **env})


def _tensorboard_scalars(directory: Path) -> dict[tuple[str, int], float]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(directory))
    events.Reload()
    return {(tag, e.step): e.value for tag in events.Tags()["scalars"] for e in events.Scalars(tag)}


def _wandb_records(run_dir: Path) -> list[dict]:
    """The records of the run's ``.wandb`` transaction log, read by wandb's own reader (``wandb leet inspect``)."""
    out = subprocess.run([sys.executable, "-m", "wandb", "leet", "inspect", "--json", str(run_dir)],
                         capture_output=True, text=True, timeout=120, check=True).stdout
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


@pytest.mark.parametrize("executor", ["method-workers",
                                      pytest.param("ray", marks=[pytest.mark.ray, pytest.mark.slow])])
def test_offline_run_mirrors_every_tensorboard_scalar_and_the_config(tmp_path, executor):
    """``fdrl train --track`` of two methods in two worker processes (``rl.parallel_methods``) or as two Ray tasks
    (``--executor ray``): the workers' scalars reach the main process's W&B run, each under its TensorBoard
    directory (``fdrl.workers.reporting`` relays them through the progress queue, a Ray queue for Ray)."""
    pytest.importorskip("wandb")
    if executor == "ray":
        pytest.importorskip("ray")
    out, wandb_dir = tmp_path / "run", tmp_path / "wandb-dir"
    env = {"WANDB_MODE": "offline", "WANDB_DIR": str(wandb_dir), "WANDB_API_KEY": ""}
    assert _fdrl(["collect", *SMOKE, "--out", str(out)], env).returncode == 0  # local's offline dataset
    result = _fdrl(["train", *SMOKE, *EXECUTORS[executor], "--out", str(out), "--track",
                    "--wandb-project", "fdrl-test"], env)
    assert result.returncode == 0, result.stderr
    assert "tracking: W&B run run-train (offline)" in result.stdout
    (run_dir,) = (wandb_dir / "wandb").glob("offline-run-*")
    records = _wandb_records(run_dir)

    for method in ("raw", "local"):
        prefix = f"rl/{method}/reach-v3/seed0/"
        history: dict[tuple[str, int], float] = {}
        for item in (r["history"]["item"] for r in records if r["type"] == "history"):
            if prefix + "step" in item:
                history.update({(key.removeprefix(prefix), item[prefix + "step"]): value for key, value in item.items()
                                if key.startswith(prefix) and key != prefix + "step"})
        scalars = _tensorboard_scalars(out / "tensorboard" / "rl" / method / "reach-v3" / "seed0")
        assert {step for _, step in scalars} == {100, 200}  # two evaluations, so two logged windows
        assert "loss/critic_loss" in {tag for tag, _ in scalars}
        assert history.keys() == scalars.keys(), method
        for key, value in scalars.items():  # TensorBoard stores float32
            assert history[key] == pytest.approx(value, rel=1e-6, abs=1e-6), (method, key)

    (run,) = [r["run"] for r in records if r["type"] == "run"]
    assert run["project"] == "fdrl-test" and run["display_name"] == "run-train"
    config = run["config"]["update"]
    expected = to_dict(load_config(None, [], file=out / "config.toml"))
    assert {section: config[section] for section in expected} == json.loads(json.dumps(expected))
    assert config["rl"]["total_steps"] == 200


def test_track_without_wandb_is_one_line_error_naming_the_extra(tmp_path):
    out = tmp_path / "run"
    result = _fdrl(["train", *SMOKE, "--out", str(out), "--track"], {}, prelude="sys.modules['wandb'] = None; ")
    assert result.returncode == 2
    assert "pip install 'fdrl[track]'" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.stderr
    assert not out.exists()  # refused before the run directory is written
