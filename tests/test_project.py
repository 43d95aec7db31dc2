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


def _pins() -> dict[str, str]:
    from packaging.utils import canonicalize_name

    pins = {}
    for line in (REPO / "constraints.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, sep, version = line.partition("==")
            assert sep, f"constraints.txt: {line!r} is not an exact pin (name==version)"
            pins[canonicalize_name(name)] = version
    return pins


def test_constraints_pin_every_distribution_the_two_commands_install():
    """`make` installs `.[dev]` with -c constraints.txt: fdrl's dependencies, the dev extra's and all of theirs (walked
    through the installed distributions' metadata, extras and markers as pip evaluates them), pip and the build
    backend each have an exact pin there, within pyproject's range and equal to the version installed here."""
    import tomllib
    from importlib import metadata

    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name
    from packaging.version import Version

    pins = _pins()
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    roots = [*pyproject["project"]["dependencies"], *pyproject["project"]["optional-dependencies"]["dev"], "pip",
             *pyproject["build-system"]["requires"]]
    todo: list[tuple[Requirement, tuple[str, ...]]] = [(Requirement(r), ()) for r in roots]
    seen, problems = set(), []
    while todo:
        requirement, wanted_extras = todo.pop()
        if requirement.marker is not None and not any(requirement.marker.evaluate({"extra": e})
                                                      for e in wanted_extras or ("",)):
            continue
        name = canonicalize_name(requirement.name)
        if (name, frozenset(requirement.extras)) in seen:
            continue
        seen.add((name, frozenset(requirement.extras)))
        if name not in pins:
            problems.append(f"{requirement} is not pinned")
            continue
        if not requirement.specifier.contains(pins[name], prereleases=True):
            problems.append(f"{name}=={pins[name]} is outside {requirement}")
        try:
            installed = metadata.version(requirement.name)
        except metadata.PackageNotFoundError:
            problems.append(f"{name} is pinned but not installed here")
            continue
        if Version(installed).public != Version(pins[name]).public:
            problems.append(f"{name}: {installed} installed, {pins[name]} pinned")
        todo += [(Requirement(r), tuple(requirement.extras)) for r in metadata.requires(requirement.name) or []]
    assert {"torch", "metaworld", "mujoco", "ray", "pyarrow", "import-linter"} <= {n for n, _ in seen}
    assert not problems, "constraints.txt (take versions from `pip freeze --all`): " + "; ".join(sorted(problems))


def test_no_dated_measurements_in_build_files():
    """Measurements (with their date, commit and machine) live in docs/, not in the Makefile or constraints.txt."""
    import re

    for name in ("Makefile", "constraints.txt"):
        text = (REPO / name).read_text()
        assert not re.search(r"20\d\d-\d\d-\d\d|\d+(\.\d+)? ?(s|ms|min)\b(?! *=)", text), name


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
