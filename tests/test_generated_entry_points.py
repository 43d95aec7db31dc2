"""The Flower and Ray entry points with generated hostile values: ``flwr run``'s ``--run-config`` (run-dir, method)
as the fdrl ServerApp reads it, ``run.address`` as the Ray executor checks it, ``run.storage`` URIs with unknown
schemes. Each is accepted or a one-line ``ConfigError`` naming the key and the fix, never another exception."""

from __future__ import annotations

import string
import tempfile
from pathlib import Path

import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from fdrl.config import PRETRAIN_METHODS, load_config, to_toml
from fdrl.errors import ConfigError
from fdrl.federation.flower.server_app import read_run_config
from fdrl.ray_executor import check_address, parse_address
from fdrl.storage import open_storage
from tests.generated import FIX_WORDS, examples

USER_VALUES = st.one_of(st.text(max_size=30), st.integers(), st.floats(), st.booleans(),
                        st.sampled_from(["", " ", "fdrl", "fedavg", "FDRL", "runs/default", "/nonexistent/é"]))


def one_line(exc: BaseException, *names: str) -> None:
    text = str(exc)
    assert "\n" not in text and "\r" not in text, text
    for name in names:
        assert name in text, (name, text)
    assert FIX_WORDS.search(text), text


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("flower") / "run é"
    root.mkdir()
    (root / "config.toml").write_text(to_toml(load_config("smoke")))
    return root


@examples(150)
@given(run_dir_value=st.one_of(USER_VALUES, st.just("RUN")), method=USER_VALUES | st.sampled_from(PRETRAIN_METHODS),
       drop=st.sampled_from([(), ("run-dir",), ("method",)]))
@example(run_dir_value="RUN", method="fdrl", drop=())
def test_flower_run_config(run_dir_value, method, drop, run_dir):
    run_config = {"run-dir": str(run_dir) if run_dir_value == "RUN" else run_dir_value, "method": method}
    for key in drop:
        del run_config[key]
    try:
        layout, got = read_run_config(run_config)
    except ConfigError as exc:
        one_line(exc, "--run-config")
        assert "run-dir" in str(exc) or "method" in str(exc)
        return
    assert layout.config.is_file() and got in PRETRAIN_METHODS


HOSTS = st.one_of(st.sampled_from(["127.0.0.1", "[::1]", "localhost", "256.1.1.1", "é", "x" * 300, " ", "a b",
                                   "ray://127.0.0.1", "::", "\x00"]), st.text(max_size=20))
PORTS = st.one_of(st.integers(-5, 70_000).map(str), st.sampled_from(["", "1", "0", "65535", "65536", "²", "١٢",
                                                                     "6379 ", "+1", "1e3"]), st.text(max_size=5))


@examples(150)
@given(address=st.one_of(st.builds(lambda h, p: f"{h}:{p}", HOSTS, PORTS), st.text(max_size=30),
                         st.sampled_from(["", "auto", "AUTO", ":", "::1", "ray://"])))
@example(address="127.0.0.1:1")
@example(address="a:²")
def test_ray_address(address):
    try:
        check_address(address, timeout_s=0.2)
    except ConfigError as exc:
        one_line(exc, "run.address", "--address")
        return
    assert address in ("", "auto") or parse_address(address) is not None  # (something answered there)


NETWORK_SCHEMES = {"s3", "gs", "gcs", "hdfs", "viewfs", "abfs", "abfss", "file", "local", "mock"}
"""pyarrow's own schemes: they reach a network (or this machine's root) and are not hostile input here."""


@examples(100)
@given(scheme=st.text(string.ascii_letters + string.digits + "+-.", min_size=1, max_size=8)
       .filter(lambda s: s.lower() not in NETWORK_SCHEMES), rest=st.text(max_size=20))
@example(scheme="nosuchfs", rest="bucket/x")
def test_storage_uri_with_an_unknown_scheme(scheme, rest):
    with pytest.raises(ConfigError) as info:
        open_storage(f"{scheme}://{rest}")
    one_line(info.value, "run.storage", "--storage")


@examples(50)
@given(text=st.text(max_size=30).filter(lambda s: "://" not in s and not s.startswith("/")))
def test_storage_that_is_neither_a_path_nor_a_uri(text):
    with pytest.raises(ConfigError) as info:
        open_storage(text)
    one_line(info.value, "run.storage", "--storage")


def test_storage_under_a_regular_file():
    with tempfile.NamedTemporaryFile() as f, pytest.raises(ConfigError) as info:
        open_storage(str(Path(f.name) / "store"))
    one_line(info.value, "run.storage")
