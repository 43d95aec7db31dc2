"""The `fdrl` command: collection through the CLI and one-line errors without tracebacks."""

from __future__ import annotations

import subprocess
import sys

import pytest

from fdrl.cli import main
from fdrl.data import load_client_data
from fdrl.layout import RunLayout


def test_collect_smoke_writes_loadable_minari_datasets(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["collect", "--preset", "smoke", "--out", str(out), "--set", "run.tasks=reach-v3,window-open-v3",
            "--set", "run.episode_steps=30"]
    assert main(args) == 0
    layout = RunLayout(out)
    assert layout.config.is_file()
    for task in ("reach-v3", "window-open-v3"):
        data = load_client_data(layout.dataset(task), task)
        assert len(data.train) > 0 and len(data.validation) > 0
    before = (layout.dataset("reach-v3") / "manifest.json").stat().st_mtime_ns
    capsys.readouterr()
    assert main(args) == 0  # the same command again does no work
    assert "nothing to do" in capsys.readouterr().out
    assert (layout.dataset("reach-v3") / "manifest.json").stat().st_mtime_ns == before


def test_changed_config_on_existing_run_dir_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["collect", "--preset", "smoke", "--out", str(out), "--set", "run.tasks=reach-v3",
                 "--set", "run.episode_steps=20"]) == 0
    assert main(["collect", "--preset", "smoke", "--out", str(out), "--set", "run.tasks=reach-v3"]) == 2
    assert "was created with a different config" in capsys.readouterr().err


@pytest.mark.parametrize(("args", "expected"), [
    (["collect", "--preset", "smoke", "--set", "run.tasks=reach"], "unknown task 'reach' (did you mean reach-v3?)"),
    (["collect", "--preset", "smoke", "--set", "rl.totl_steps=5"], "did you mean rl.total_steps?"),
    (["collect", "--preset", "smok"], "unknown preset 'smok'"),
    (["report", "/nonexistent/run"], "is not a run directory"),
])
def test_errors_are_one_line_without_traceback(args, expected, tmp_path):
    result = subprocess.run([sys.executable, "-m", "fdrl.cli", *args, "--out", str(tmp_path / "r")]
                            if args[0] != "report" else [sys.executable, "-m", "fdrl.cli", *args],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert expected in result.stderr
    assert "Traceback" not in result.stderr + result.stdout
    assert len(result.stderr.strip().splitlines()) == 1


def test_run_prints_the_deviations_from_the_paper(tmp_path, capsys, monkeypatch):
    from fdrl import commands
    from fdrl.execution import RunSummary

    monkeypatch.setattr(commands, "run_all", lambda config, layout, progress: RunSummary())
    assert main(["run", "--preset", "paper", "--out", str(tmp_path / "p")]) == 0
    out = capsys.readouterr().out
    assert "deviations from the paper: none" in out and "rl.eval_every=5000 (inferred)" in out
    assert main(["run", "--preset", "paper", "--out", str(tmp_path / "q"), "--set",
                 "rl.actor_preactivation_penalty=0.1", "--set", "report.ci_method=bootstrap"]) == 0
    out = capsys.readouterr().out
    assert "rl.actor_preactivation_penalty" in out and "deviations from the paper: none" not in out
