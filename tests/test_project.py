"""The two commands exist and CI runs the test command."""

from __future__ import annotations

from .conftest import REPO


def test_readme_gives_the_two_commands():
    readme = (REPO / "README.md").read_text()
    assert "make demo" in readme and "make test" in readme


def test_ci_runs_make_test_and_rejects_empty_runs():
    ci = (REPO / ".ci" / "run").read_text()
    assert "make test" in ci and "passed" in ci


def test_makefile_has_demo_and_test_on_the_project_venv():
    makefile = (REPO / "Makefile").read_text()
    assert "demo:" in makefile and "test:" in makefile
    assert "pip install --quiet -c constraints.txt" in makefile and '-e ".[dev]"' in makefile
    assert "--preset demo" in makefile


def test_exact_pins_live_in_the_constraints_file_and_dev_leaves_out_sb3():
    """pyproject.toml declares ranges; constraints.txt the tested versions (torch's CPU build) that make uses."""
    import tomllib

    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert not [d for d in project["dependencies"] if "==" in d]
    assert any(d.startswith("scipy") for d in project["dependencies"])
    assert not any("stable-baselines3" in d for d in project["optional-dependencies"]["dev"])
    assert any("stable-baselines3" in d for d in project["optional-dependencies"]["bench"])
    pins = [line.split("#")[0].strip() for line in (REPO / "constraints.txt").read_text().splitlines()]
    assert "torch==2.13.0" in pins and "metaworld==3.1.1" in pins
    assert "$(STAMP): pyproject.toml constraints.txt" in (REPO / "Makefile").read_text()


def test_tests_do_not_import_stable_baselines3():
    module = "stable_" + "baselines3"  # (spelled in two parts so that this file passes its own check)
    for path in sorted((REPO / "tests").glob("*.py")):
        assert f"import {module}" not in path.read_text() and f"from {module}" not in path.read_text(), path.name


def test_the_wheel_ships_every_preset_and_the_papers_table(tmp_path):
    """`pip install fdrl` (not editable) must still find `--preset NAME` and the paper's Table 2: both are package
    data; in the repository `configs/` and `results/paper/table2.csv` are links to them."""
    import subprocess
    import sys
    import zipfile

    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                            "-w", str(tmp_path), str(REPO)], capture_output=True, text=True, timeout=600)
    assert built.returncode == 0, built.stderr[-2000:]
    (wheel,) = tmp_path.glob("fdrl-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    presets = sorted(p.name for p in (REPO / "configs").glob("*.toml"))
    assert {"demo.toml", "paper.toml", "smoke.toml", "table2.toml"} <= set(presets)
    assert {f"fdrl/presets/{name}" for name in presets} <= names
    assert "fdrl/evaluation/paper_table2.csv" in names
    assert (REPO / "results" / "paper" / "table2.csv").read_text().startswith("task,method,final_success")
