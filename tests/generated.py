"""Shared parts of the generated (hypothesis) hostile-input tests, ``tests/test_generated_*.py``.

``examples(n)``: the number of generated cases a property tries; ``make test`` runs ``n``, ``make fuzz`` sets
``FDRL_FUZZ_EXAMPLES`` (cases per property) for many more, and ``FDRL_FUZZ_RUNS`` for the property that runs
stages. Hypothesis keeps no example database (``database=None``). Under ``make test`` the draws are derandomized
(the same cases on every run, so CI's verdict does not depend on luck); under ``make fuzz`` every run draws afresh,
and a failure prints the falsifying example to rerun by hand.
"""

from __future__ import annotations

import json
import math
import os
import re
from typing import Any

from hypothesis import HealthCheck, settings

TINY_TASK = "reach-v3"
# one client, 60-step episodes: what test_bad_input's runs use; a key's generated value comes after these
TINY = ["--preset", "smoke", "--set", f"run.tasks={TINY_TASK}", "--set", "run.episode_steps=60",
        "--set", "representation.batch_size=32", "--set", "rl.total_steps=100", "--set", "rl.learning_starts=50",
        "--set", "rl.eval_every=100", "--set", "rl.checkpoint_every=100", "--set", "rl.batch_size=32",
        "--set", "run.torch_threads=1"]
FUZZ_EXAMPLES = os.environ.get("FDRL_FUZZ_EXAMPLES")
FUZZ_RUNS = os.environ.get("FDRL_FUZZ_RUNS")
"""Cases of the property that runs accepted values through the whole pipeline (unset: it is skipped)."""


def examples(n: int, override: str | None = FUZZ_EXAMPLES) -> settings:
    """Hypothesis settings for a property: ``n`` cases (``override``: ``FDRL_FUZZ_EXAMPLES`` under ``make fuzz``),
    no deadline (the machine is shared), no database; derandomized unless ``make fuzz`` sets the override."""
    count = int(override) if override else n
    return settings(max_examples=count, deadline=None, database=None, derandomize=not override,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture])


def toml_literal(value: Any) -> str:
    """``value`` as the TOML literal ``--set key=...`` parses (strings as JSON-escaped basic strings)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_literal(v) for v in value) + "]"
    raise TypeError(value)


FIX_WORDS = re.compile(r"choose|write|use |set |raise|lower|fix|did you mean|must be|is not one of|minimum|maximum|"
                       r"create|move it|change its|name a|pass |valid \w+:|start |check |list each", re.IGNORECASE)
"""A refusal says what to do: one of these phrases (with the key or path it names)."""


def assert_refusal(rc: int, err: str, *names: str) -> str:
    """Exit 2, one ``error:`` line (no traceback) that holds every name in ``names`` and a fix."""
    assert rc == 2, err
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    line = lines[0]
    assert line.startswith("error: "), line
    for name in names:
        assert name in line, (name, line)
    assert FIX_WORDS.search(line), f"no fix in: {line}"
    return line
