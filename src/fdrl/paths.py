"""The paths a command names, checked before anything is written (one-line ``ConfigError``s), and the default run
directory. Light on purpose: ``fdrl --help`` imports it (``fdrl.cli``)."""

from __future__ import annotations

import os
from pathlib import Path

from fdrl.errors import ConfigError

DEFAULT_OUT = Path("runs/default")

RUN_SUBDIRS = ("data", "pretrain", "rl", "report", "stages", "tensorboard")
"""The directories fdrl keeps in a run directory (``fdrl.layout.RunLayout``)."""


def _nearest_existing(path: Path) -> Path:
    """``path`` or its nearest ancestor that exists (a dangling symlink counts as existing)."""
    while not os.path.lexists(path) and path != path.parent:
        path = path.parent
    return path

def check_directory(path: Path, flag: str, *, must_exist: bool = False) -> None:
    """A one-line ``ConfigError`` unless ``path`` (the argument ``flag``) is a directory fdrl can write in, or a
    new one it can create (missing parents are created): not a regular file (nor a file above it), not a
    dangling symlink, not without write permission. Spaces and non-ASCII characters are fine."""
    if os.path.islink(path) and not path.exists():
        raise ConfigError(f"{flag} {path} is a symlink to {os.readlink(path)}, which does not exist; create its "
                          f"target or choose another {flag}")
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{flag} {path} is a file, not a directory; choose a directory for {flag}")
    if must_exist and not path.exists():
        return  # the command names what is missing (e.g. "not a run directory")
    existing = _nearest_existing(path)
    if existing != path and not existing.is_dir():
        what = "a symlink whose target does not exist" if os.path.islink(existing) else "a file"
        raise ConfigError(f"{flag} {path}: {existing} is {what}, so the directory cannot be created; choose "
                          f"another {flag}")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ConfigError(f"{flag} {path}: no permission to write in {existing}; choose a directory you can write "
                          f"in, or change its permissions")


def check_run_directory(path: Path, flag: str = "--out", *, must_exist: bool = False) -> None:
    """``check_directory``, and in an existing run directory every path fdrl keeps there of the right kind
    (``config.toml`` a file; data/, pretrain/, rl/, report/, stages/ directories) and writable."""
    check_directory(path, flag, must_exist=must_exist)
    if not path.is_dir():
        return
    config = path / "config.toml"
    if os.path.lexists(config) and not config.is_file():
        raise ConfigError(f"{flag} {path}: {config} is not a regular file; move it away (fdrl keeps the run's "
                          f"config there) or choose another {flag}")
    for name in RUN_SUBDIRS:
        sub = path / name
        if os.path.lexists(sub) and not sub.is_dir():
            raise ConfigError(f"{flag} {path}: {sub} is not a directory; move it away (fdrl keeps its {name} "
                              f"files there) or choose another {flag}")
        if sub.is_dir() and not os.access(sub, os.W_OK | os.X_OK):
            raise ConfigError(f"{flag} {path}: no permission to write in {sub}; change its permissions or choose "
                              f"another {flag}")


def check_input_file(path: Path, flag: str) -> None:
    """A one-line ``ConfigError`` unless ``path`` (the argument ``flag``) is a regular file this process can read."""
    if os.path.islink(path) and not path.exists():
        raise ConfigError(f"{flag} {path} is a symlink to {os.readlink(path)}, which does not exist; fix {flag}")
    if path.is_dir():
        raise ConfigError(f"{flag} {path} is a directory, not a file; name a file for {flag}")
    if not path.exists():
        raise ConfigError(f"{flag} {path} does not exist; name an existing file for {flag}")
    if not os.access(path, os.R_OK):
        raise ConfigError(f"{flag} {path}: no permission to read it; change its permissions or copy it")
