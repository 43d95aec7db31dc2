"""Every command's path arguments tried with generated hostile paths through the real ``fdrl`` command.

``--out`` (collect, pretrain, train, run, study), ``--results`` (study), ``--config``, RUN_DIR and ``--paper``
(report), ``--storage`` (the Ray executor) and the directories inside a run directory (data/, pretrain/, rl/,
report/, stages/, config.toml) get: a regular file where a directory is expected and the reverse, a missing parent,
a dangling symlink (and one above the path), a symlink to a directory, names with spaces and non-ASCII characters.
A directory without write permission is tried as a non-root user: the tests run as root, which permission bits do
not stop, so a forked child drops to uid/gid 65534 (nobody) after the CLI's modules are loaded and runs the
command there (``as_nobody``). Each case is refused with exit 2 and one ``error:`` line naming the path and the
fix, and no file appears anywhere under the test's directory; or it is accepted: the path checks pass, and the
command goes on to the config's own validation (a deliberately bad ``--set`` stops it there, naming that key).
``test_a_path_with_spaces_and_non_ascii_runs`` runs a real collection into such a path.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from fdrl.cli import main
from fdrl.errors import ConfigError
from fdrl.paths import check_directory, check_input_file, check_run_directory
from fdrl.preflight import validate_run
from tests.generated import TINY, assert_refusal, examples

STOP = ["--set", "rl.total_steps=0"]  # a refusal the config validation makes after the path checks passed
STOP_NEEDLE = "rl.total_steps = 0 is below its minimum 1"

NAMES = st.one_of(
    st.sampled_from(["run dir", "données é", "数据 ✓", " lead", "trail ", "-dash", "x" * 200, "ünï cödé 🚀"]),
    st.text(st.characters(blacklist_categories=("Cs", "Cc"), blacklist_characters="/\\"), min_size=1, max_size=30)
    .filter(lambda s: s not in (".", "..") and len(s.encode()) < 200))
DIR_KINDS = ("new", "missing_parent", "existing_dir", "symlink_dir", "file", "file_parent", "dangling",
             "dangling_parent")
ACCEPTED_DIR_KINDS = ("new", "missing_parent", "existing_dir", "symlink_dir")
FILE_KINDS = ("file", "dir", "dangling", "missing", "missing_parent", "symlink_file")
ACCEPTED_FILE_KINDS = ("file", "symlink_file")


def make_path(root: Path, kind: str, name: str, content: str = "") -> Path:
    """A path of ``kind`` under ``root`` whose last component is ``name`` (the file, link or dir it needs made)."""
    target = root / name
    if kind in ("new",):
        return target
    if kind == "missing_parent":
        return root / f"missing {name}" / "é parent" / name
    if kind == "existing_dir":
        target.mkdir()
    elif kind == "symlink_dir":
        (root / "real dir").mkdir()
        target.symlink_to(root / "real dir")
    elif kind in ("file", "file_parent"):
        target.write_text(content)
        return target / "below" if kind == "file_parent" else target
    elif kind == "symlink_file":
        (root / "real file").write_text(content)
        target.symlink_to(root / "real file")
    elif kind in ("dangling", "dangling_parent"):
        target.symlink_to(root / "nowhere")
        return target / "below" if kind == "dangling_parent" else target
    elif kind == "dir":
        target.mkdir()
    elif kind == "missing":
        return target
    else:
        raise ValueError(kind)
    return target


def tree(root: Path) -> set[str]:
    """Every path under ``root`` (links not followed), with each file's size: what a refusal must leave as is."""
    found = set()
    for top, dirs, files in os.walk(root):
        for entry in dirs + files:
            path = Path(top) / entry
            found.add(f"{path.relative_to(root)}:{path.lstat().st_size if path.is_file() else '-'}")
    return found


def run_cli(capsys, argv: list[str]) -> tuple[int, str]:
    capsys.readouterr()
    rc = main([str(a) for a in argv])
    return rc, capsys.readouterr().err


DIR_COMMANDS = {
    "collect --out": lambda p, root: ["collect", *TINY, *STOP, "--out", p],
    "pretrain --out": lambda p, root: ["pretrain", *TINY, *STOP, "--out", p],
    "train --out": lambda p, root: ["train", *TINY, *STOP, "--out", p],
    "run --out": lambda p, root: ["run", *TINY, *STOP, "--out", p],
    "study --out": lambda p, root: ["study", "--preset", "smoke", *STOP, "--out", p, "--results", root / "results"],
    "study --results": lambda p, root: ["study", "--preset", "smoke", *STOP, "--out", root / "work", "--results", p],
    "report RUN_DIR": lambda p, root: ["report", p],
}


@examples(120)
@given(command=st.sampled_from(sorted(DIR_COMMANDS)), kind=st.sampled_from(DIR_KINDS), name=NAMES)
@example(command="run --out", kind="file", name="run dir é")
@example(command="collect --out", kind="dangling_parent", name="数据")
@example(command="study --results", kind="file_parent", name="r")
def test_directory_arguments(command, kind, name, capsys, tmp_path_factory):
    root = Path(tempfile.mkdtemp(dir=tmp_path_factory.getbasetemp()))
    path = make_path(root, kind, name)
    before = tree(root)
    rc, err = run_cli(capsys, DIR_COMMANDS[command](path, root))
    if command == "report RUN_DIR":  # nothing here is a run directory: refused, naming the path, whatever kind
        assert_refusal(rc, err, str(path))
    elif kind in ACCEPTED_DIR_KINDS:
        check_run_directory(path)  # the path checks pass ...
        assert_refusal(rc, err, STOP_NEEDLE)  # ... and the config's validation is what stops the command
    else:
        assert_refusal(rc, err, str(path))
    assert tree(root) == before, "a refused command wrote into the test directory"


FILE_COMMANDS = {
    "--config": lambda p, root: ["collect", "--config", p, *STOP, "--out", root / "out"],
    "report --paper": lambda p, root: ["report", root / "no run", "--paper", p],
}


@examples(60)
@given(command=st.sampled_from(sorted(FILE_COMMANDS)), kind=st.sampled_from(FILE_KINDS), name=NAMES)
@example(command="--config", kind="dir", name="config é.toml")
def test_file_arguments(command, kind, name, capsys, tmp_path_factory):
    root = Path(tempfile.mkdtemp(dir=tmp_path_factory.getbasetemp()))
    path = make_path(root, kind, name, content='[run]\ntasks = ["reach-v3"]\n')
    before = tree(root)
    rc, err = run_cli(capsys, FILE_COMMANDS[command](path, root))
    if kind in ACCEPTED_FILE_KINDS:
        check_input_file(path, "--config")
        # --config: the config's validation stops it; --paper: the (missing) run directory does
        assert_refusal(rc, err, STOP_NEEDLE if command == "--config" else "not a run directory")
    else:
        assert_refusal(rc, err, str(path))
    assert tree(root) == before


RUN_ENTRIES = ("config.toml", "data", "pretrain", "rl", "report", "stages", "tensorboard")


@pytest.mark.parametrize("entry", RUN_ENTRIES)
@pytest.mark.parametrize("kind", ["wrong_kind", "dangling"])
def test_the_directories_inside_a_run_directory(entry, kind, capsys, tmp_path):
    """A run directory whose data/, stages/, ... is a file (config.toml: a directory) or a dangling symlink."""
    run = tmp_path / "run é"
    run.mkdir()
    target = run / entry
    if kind == "dangling":
        target.symlink_to(tmp_path / "gone")
    elif entry == "config.toml":
        target.mkdir()
    else:
        target.write_text("not a directory")
    before = tree(tmp_path)
    rc, err = run_cli(capsys, ["run", *TINY, "--out", run])
    assert_refusal(rc, err, str(target))
    assert tree(tmp_path) == before


@pytest.mark.parametrize("kind", ["file", "dangling", "relative", "scheme"])
def test_storage_argument(kind, capsys, tmp_path):
    """``--storage`` with ``--executor ray``: refused in one line before Ray starts (address 127.0.0.1:1 is never
    asked: the storage is checked first only if the address answers, so the address is left empty here)."""
    storage = {"file": make_path(tmp_path, "file", "store é"), "dangling": make_path(tmp_path, "dangling", "s"),
               "relative": "relative dir/x", "scheme": "nosuchfs://bucket/x"}[kind]
    before = tree(tmp_path)
    rc, err = run_cli(capsys, ["run", *TINY, "--executor", "ray", "--storage", storage, "--out", tmp_path / "out"])
    assert_refusal(rc, err, "run.storage", str(storage))
    assert tree(tmp_path) == before


def test_storage_directory_is_accepted_by_the_validation(tmp_path):
    from fdrl.config import load_config

    config = load_config("smoke", ["run.executor=ray", f'run.storage="{tmp_path / "store é"}"'])
    validate_run(config, "run")  # a directory to be created: accepted (the Ray executor then runs the stages)


def test_a_path_with_spaces_and_non_ascii_runs(capsys, tmp_path):
    """Accepted and runs: a real collection (one task, 2 + 2 episodes of 60 steps) into such a path, its parents
    missing."""
    out = tmp_path / "missing parent" / "données run ✓"
    rc, err = run_cli(capsys, ["collect", *TINY, "--out", out])
    assert rc == 0, err
    assert (out / "data" / "reach-v3" / "manifest.json").is_file()


# ----------------------------------------------------------------------------- without write permission


def as_nobody(fn) -> tuple[int, str]:
    """``fn()`` (returning an exit status) as uid/gid 65534 in a forked child when this process is root (else
    here); its stderr (fd 2) comes back. The CLI's modules must already be loaded: nobody cannot read the venv."""
    if os.geteuid() != 0:
        return fn(), ""
    fd, err_name = tempfile.mkstemp()
    os.close(fd)
    os.chmod(err_name, 0o666)
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        code = 70
        try:
            os.setgroups([])
            os.setgid(65534)
            os.setuid(65534)
            fd = os.open(err_name, os.O_WRONLY)
            os.dup2(fd, 2)
            os.dup2(fd, 1)
            sys.stdout = sys.stderr = open(fd, "w", encoding="utf-8", closefd=False)  # noqa: SIM115 (not pytest's capture)
            code = fn()
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    text = Path(err_name).read_text()
    os.unlink(err_name)
    return os.waitstatus_to_exitcode(status), text


@pytest.fixture
def shared_dir():
    """A directory nobody can traverse (pytest's tmp_path is root's, mode 700); the cases make read-only parts."""
    root = Path(tempfile.mkdtemp(prefix="fdrl-perm-"))
    root.chmod(0o755)
    main(["collect", "--preset", "smoke", *STOP, "--out", str(root / "warm")])  # load every module the CLI uses
    yield root
    for top, dirs, _ in os.walk(root):
        for d in dirs:
            os.chmod(os.path.join(top, d), 0o755)
    import shutil

    shutil.rmtree(root)


@pytest.mark.parametrize("case", ["out_in_read_only_dir", "read_only_run_dir", "read_only_data", "unreadable_config",
                                  "read_only_report_dir"])
def test_without_write_permission_as_a_non_root_user(case, shared_dir):
    root = shared_dir
    locked = root / "locked é"
    locked.mkdir()
    (locked / "data").mkdir()
    (locked / "config.toml").write_text('[run]\ntasks = ["reach-v3"]\n')
    (root / "open").mkdir(mode=0o777)
    (root / "open").chmod(0o777)  # (mkdir's mode is masked by the umask)
    config = root / "config é.toml"
    config.write_text('[run]\ntasks = ["reach-v3"]\n')
    argv, named = {
        "out_in_read_only_dir": (["collect", *TINY, "--out", locked / "new run"], locked),
        "read_only_run_dir": (["collect", *TINY, "--out", locked], locked),
        "read_only_data": (["collect", *TINY, "--out", locked], locked / "data"),
        "unreadable_config": (["collect", "--config", config, "--out", root / "open" / "out"], config),
        "read_only_report_dir": (["report", locked], locked),
    }[case]
    for path in (locked, locked / "data", config):
        path.chmod(0o444 if path.is_file() else 0o555)
    if case == "read_only_data":
        locked.chmod(0o777)
    if case == "unreadable_config":
        config.chmod(0o000)
    before = tree(root)
    rc, err = as_nobody(lambda: main([str(a) for a in argv]))
    assert_refusal(rc, err, str(named), "permission")
    assert tree(root) == before


def test_config_checks_refuse_before_paths_are_written(tmp_path):
    """The library checks alone (no CLI): a file where the run directory should be."""
    (tmp_path / "f").write_text("")
    with pytest.raises(ConfigError, match="is a file, not a directory"):
        check_directory(tmp_path / "f", "--out")
