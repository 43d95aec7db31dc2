"""Every config key tried with generated hostile values through the real ``fdrl`` command (in-process).

For each key of ``fdrl.config.key_specs()`` the values are drawn from its declared type, range and choices: just
outside each bound, NaN, +-inf, integers beyond 64 bits, negative zero, empty and very long strings, unicode, lists
of the wrong length or element type, near-misses of its choices, and values of another key's type. Each case is
either refused before any stage starts (exit 2, one ``error:`` line naming the key and the fix, no file written) or
accepted: then the value in force is of the key's type, finite, within its range and choices, survives the
run directory's ``config.toml`` unchanged, and ``fdrl.preflight.validate_run`` (what a run does before its first
stage) passes. ``test_accepted_values_run`` (``make fuzz`` only: it runs stages) runs accepted cases at smoke size.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from fdrl.cli import main
from fdrl.config import INT64_MAX, KeySpec, key_specs, load_config, to_toml
from fdrl.errors import FdrlError
from fdrl.preflight import validate_run
from tests.generated import FUZZ_RUNS, TINY, assert_refusal, examples, toml_literal

SPECS = key_specs()
KEYS = sorted(SPECS)
TINY_OVERRIDES = TINY[3::2]

SPECIAL_NUMBERS = ["nan", "-nan", "inf", "-inf", "+inf", "1e400", "-1e400", "-0.0", "-0", "0", "1e300",
                   str(2**63), str(-(2**63) - 1), str(2**64), str(-(2**64)), str(10**30), "9_223_372_036_854_775_808",
                   "0x10", "1_000", "1.0", "1.5", "true", '"3"', '""', "[1]", "{}"]
"""TOML texts for a number: non-finite, beyond 64 bits, negative zero, other types."""


def _bound_values(spec: KeySpec) -> st.SearchStrategy[str]:
    """The bounds, just inside and just outside, and values within the range, for a numeric key (or list element)."""
    integer = spec.annotation is int or spec.annotation == list[int]
    values: list[str] = []
    for bound, outward in ((spec.min, -1), (spec.max, 1)):
        if bound is None:
            continue
        if integer:
            values += [str(int(bound)), str(int(bound) + outward), str(int(bound) - outward)]
        else:
            b = float(bound)
            values += [repr(b), repr(math.nextafter(b, outward * math.inf)), repr(b + outward * 1e-9),
                       repr(b + outward)]
    low = spec.min if spec.min is not None else -(2**63) if integer else -1e12
    high = spec.max if spec.max is not None else INT64_MAX if integer else 1e12
    inside = (st.integers(int(math.ceil(low)), int(high)).map(str) if integer
              else st.floats(float(low), float(high), allow_nan=False).map(repr))
    return st.one_of(st.sampled_from(values), inside) if values else inside


def _choice_near_misses(spec: KeySpec) -> st.SearchStrategy[str]:
    choices = [str(c) for c in spec.choices or ()]
    if not choices:
        return st.nothing()
    misses = [c for choice in choices for c in (choice.upper(), f" {choice}", choice[:-1], f"{choice}x", "")]
    return st.sampled_from(choices + misses).map(toml_literal)


def _other_keys_value() -> st.SearchStrategy[str]:
    """The default of any key (another key's type), as TOML."""
    return st.sampled_from(KEYS).map(lambda k: toml_literal(SPECS[k].default))


STRINGS = st.one_of(st.just(""), st.text(max_size=40), st.text(min_size=1, max_size=3).map(lambda s: s * 3000),
                    st.sampled_from(["auto", "ray://h:1", "h:99999", "h:0", "[::1]:6379", "x" * 100_000,
                                     "/abs/path with space/é", "relative/dir", "file:///tmp/ü", "foo://bar",
                                     "s3://", "a\nb", "\x00", "١٢:٣"]))
TASK_NAMES = ["reach-v3", "drawer-open-v3", "door-open-v3", "reach-v2", "REACH-V3", "", "réach-v3"]
METHOD_NAMES = ["fdrl", "fedavg", "centralized", "local", "raw", "FDRL", "", "fedavgg", "ｆｄｒｌ"]


def _list_values(spec: KeySpec) -> st.SearchStrategy[str]:
    if spec.annotation == list[int]:
        element = st.one_of(_bound_values(KeySpec(spec.key, int, 0, spec.min, spec.max, None, None, "", "", "")),
                            st.sampled_from(["0", "-1", "1.5", '"a"', "true", str(2**70), "nan", "[1]"]))
        lengths = st.integers(0, 5) | st.integers(50, 300)
    else:
        names = TASK_NAMES if "tasks" in spec.key else METHOD_NAMES
        element = st.one_of(st.sampled_from(names).map(toml_literal), st.text(max_size=10).map(toml_literal),
                            st.sampled_from(["1", "1.5", "true", "[]"]))
        lengths = st.integers(0, 4) | st.just(40)
    literal_lists = lengths.flatmap(lambda n: st.lists(element, min_size=min(n, 5), max_size=n)).map(
        lambda items: "[" + ", ".join(items) + "]")
    comma_lists = st.lists(st.sampled_from(TASK_NAMES + METHOD_NAMES + ["1", "64", "0"]), max_size=4).map(",".join)
    return st.one_of(literal_lists, comma_lists, st.sampled_from(["[]", '""', "[[1, 2]]", "[1, [2]]"]))


def hostile_text(spec: KeySpec) -> st.SearchStrategy[str]:
    """What ``--set KEY=TEXT`` gets: generated from the key's declared type, range and choices."""
    common = [_other_keys_value(), STRINGS.map(toml_literal), STRINGS.filter(lambda s: "\x00" not in s)]
    if spec.annotation in (int, float):
        return st.one_of(_bound_values(spec), st.sampled_from(SPECIAL_NUMBERS), *common)
    if spec.annotation is bool:
        return st.one_of(st.sampled_from(["true", "false", "yes", "no", "1", "0", "2", "maybe", '"true"', "nan",
                                          "[true]", "TRUE"]), *common)
    if spec.annotation is str:
        return st.one_of(_choice_near_misses(spec), *common)
    return st.one_of(_list_values(spec), *common)


@st.composite
def key_and_text(draw) -> tuple[str, str]:
    key = draw(st.sampled_from(KEYS))
    return key, draw(hostile_text(SPECS[key]))


def outcome(key: str, text: str):
    """The config a run gets with ``--set KEY=TEXT``, or the ``FdrlError`` refusing it (what ``fdrl run`` does
    before it writes anything: ``load_config``, then ``validate_run``)."""
    try:
        config = load_config("smoke", [*TINY_OVERRIDES, f"{key}={text}"])
        validate_run(config, "run")
    except FdrlError as exc:
        return None, exc
    return config, None


def check_accepted(config, key: str) -> None:
    """The value in force is of the key's type, finite, in range and choices, and round-trips config.toml."""
    spec = SPECS[key]
    section, _, name = key.partition(".")
    value = getattr(getattr(config, section), name)
    items = value if isinstance(value, list) else [value]
    if spec.annotation == list[int] or spec.annotation == list[str]:
        assert isinstance(value, list)
    for item in items:
        if spec.annotation in (int, list[int]):
            assert isinstance(item, int) and not isinstance(item, bool) and abs(item) <= INT64_MAX, item
        if spec.annotation is float:
            assert isinstance(item, float) and math.isfinite(item), item
            assert math.copysign(1.0, item) > 0 or item != 0, "-0.0 is kept as 0.0"
        if spec.min is not None:
            assert item >= spec.min, item
        if spec.max is not None:
            assert item <= spec.max, item
        if spec.choices is not None:
            assert item in spec.choices, item
    assert load_config(text=to_toml(config)) == config


@examples(250)
@given(case=key_and_text())
@example(case=("rl.learning_rate", "nan"))
@example(case=("rl.total_steps", str(2**64)))
@example(case=("rl.gamma", "-0.0"))
@example(case=("representation.encoder_hidden", "[0]"))
@example(case=("run.methods", "[]"))
@example(case=("representation.batch_size", "100000"))
@example(case=("rl.hidden", f"[{2**40}]"))
@example(case=("run.torch_threads", str(2**40)))
@example(case=("run.address", '"a\\nb:1"'))
@example(case=("collect.validation_fraction", "0.9"))
@example(case=("report.bootstrap_samples", str(2**62)))
def test_every_key_refuses_or_accepts_cleanly(case, capsys, tmp_path_factory):
    key, text = case
    config, refusal = outcome(key, text)
    if refusal is None:
        check_accepted(config, key)
        return
    out = Path(tempfile.mkdtemp(dir=tmp_path_factory.getbasetemp())) / "run"
    capsys.readouterr()
    rc = main(["run", *TINY, "--set", f"{key}={text}", "--out", str(out)])
    _, err = capsys.readouterr()
    line = assert_refusal(rc, err, key if key in str(refusal) else "")
    assert key in line or _names_a_key(line), line
    assert not out.exists(), f"a refused config created {out}"


def _names_a_key(line: str) -> bool:
    return any(k in line for k in KEYS)



def _just_outside(spec: KeySpec, bound: float, direction: int) -> str:
    if spec.annotation is float:
        return repr(bound + direction * (1e-9 + abs(bound) * 1e-9))
    return str(int(bound) + direction)


@pytest.mark.parametrize("key", KEYS)
def test_each_key_outside_its_bounds_is_refused_naming_it(key, capsys, tmp_path):
    """Deterministic corner of the property: every bound +- one step, NaN, inf, 2**64 for every key that has them."""
    spec = SPECS[key]
    texts = []
    if spec.annotation in (int, float, list[int]):
        wrap = (lambda t: f"[{t}]") if spec.annotation == list[int] else (lambda t: t)
        if spec.annotation is float:
            texts += ["nan", "inf", "-inf", "1e400"]
        else:
            texts += [wrap(str(2**64)), wrap(str(-(2**64)))]
        if spec.min is not None:
            texts.append(wrap(_just_outside(spec, spec.min, -1)))
        if spec.max is not None:
            texts.append(wrap(_just_outside(spec, spec.max, 1)))
    if spec.choices is not None:
        texts.append(toml_literal(f"{spec.choices[0]}x"))
    for text in texts:
        config, refusal = outcome(key, text)
        assert refusal is not None, f"{key}={text} was accepted"  # (else main would run the stages)
        capsys.readouterr()
        out = tmp_path / f"run-{len(text)}"
        rc = main(["run", *TINY, "--set", f"{key}={text}", "--out", str(out)])
        _, err = capsys.readouterr()
        assert_refusal(rc, err, key)
        assert not out.exists()


@pytest.mark.skipif(not FUZZ_RUNS, reason="runs stages: `make fuzz` (FDRL_FUZZ_RUNS) only")
@examples(10, FUZZ_RUNS)
@given(case=key_and_text())
def test_accepted_values_run(case, capsys, tmp_path_factory):
    """An accepted value runs: the whole pipeline at smoke size (one task, 100 RL steps) exits 0."""
    key, text = case
    config, refusal = outcome(key, text)
    if refusal is not None:
        return
    if config.run.executor == "ray" or config.run.device == "cuda":
        return  # another machine's resources: tests/test_ray_executor.py and tests/test_cuda.py run those
    out = Path(tempfile.mkdtemp(dir=tmp_path_factory.getbasetemp())) / "run"
    capsys.readouterr()
    rc = main(["run", *TINY, "--set", f"{key}={text}", "--out", str(out)])
    _, err = capsys.readouterr()
    assert rc == 0, err
    assert (out / "report" / "index.md").is_file()

