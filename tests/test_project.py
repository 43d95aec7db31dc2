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
    assert 'pip install --quiet -e ".[dev]"' in makefile and "--preset demo" in makefile
