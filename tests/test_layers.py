"""The layering of DESIGN.md, kept by a test: the import-linter contracts of pyproject.toml ([tool.importlinter]:
layers, and the forbidden imports) hold, and no fdrl import hides inside a function (where it would dodge a cycle)
except of the modules that need an optional dependency (Flower's simulation engine: flwr, Ray)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

from .conftest import REPO

SRC = REPO / "src" / "fdrl"

DEFERRED_FOR_OPTIONAL_DEPENDENCIES = {"fdrl.federation.flower"}
"""fdrl modules that may be imported inside a function: they import flwr (and Flower's simulation, Ray) at their
top, which only ``federation.engine = flower`` needs."""


def test_import_linter_contracts_hold():
    """``lint-imports`` in a process of its own (in-process, its console writes to a stream pytest may have closed)."""
    lint = Path(sys.executable).with_name("lint-imports")
    done = subprocess.run([str(lint), str(REPO / "pyproject.toml"), "--no-cache"], cwd=REPO,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, (done.stdout + done.stderr)[-6000:]


def _deferred_imports(tree: ast.AST) -> list[tuple[int, str]]:
    """``(line, module)`` of every fdrl import inside a function of ``tree``."""
    found = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            continue
        for inner in ast.walk(node):
            if isinstance(inner, ast.ImportFrom) and inner.level == 0 and inner.module:
                names = [inner.module] if inner.module != "fdrl" else [f"fdrl.{a.name}" for a in inner.names]
            elif isinstance(inner, ast.Import):
                names = [a.name for a in inner.names]
            else:
                continue
            found += [(inner.lineno, name) for name in names if name == "fdrl" or name.startswith("fdrl.")]
    return found


def test_no_fdrl_import_inside_a_function_but_for_optional_dependencies():
    hidden = []
    for path in sorted(SRC.rglob("*.py")):
        for line, module in _deferred_imports(ast.parse(path.read_text(), str(path))):
            if not any(module == m or module.startswith(m + ".") for m in DEFERRED_FOR_OPTIONAL_DEPENDENCIES):
                hidden.append(f"{path.relative_to(REPO)}:{line} imports {module}")
    assert not hidden, "move these imports to the module's top (a cycle they dodged is a layering bug):\n" + \
        "\n".join(hidden)


def test_the_checks_see_a_hidden_import():
    """The function-level check finds an import nested in a method (the contracts see those imports too)."""
    source = "class A:\n    def f(self):\n        if True:\n            from fdrl.pipeline import collect\n"
    assert _deferred_imports(ast.parse(source)) == [(4, "fdrl.pipeline")]
    assert _deferred_imports(ast.parse("from fdrl import pipeline\n")) == []
