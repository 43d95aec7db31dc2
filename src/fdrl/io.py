"""Crash-safe file I/O: every artifact is written to a temporary file and renamed into place.

Nothing is ever unpickled: tensors go through safetensors, numpy arrays through ``allow_pickle=False``.
``on_written`` lets a caller see each file as it is put in place (``fdrl.storage`` uploads it at once).
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import tempfile
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from fdrl.errors import DataError

_UMASK = os.umask(0o022)  # read the process umask once, at import (setting it back at once)
os.umask(_UMASK)


def normal_permissions(path: Path | str, directory: bool = False) -> None:
    """Give ``path`` the permissions ``open``/``mkdir`` would (``mkstemp``/``mkdtemp`` make 0600/0700)."""
    os.chmod(path, (0o777 if directory else 0o666) & ~_UMASK)


_observers: list[Callable[[Path], None]] = []


@contextmanager
def on_written(callback: Callable[[Path], None]) -> Iterator[None]:
    """While the block runs, call ``callback(path)`` in this process (any thread) with the final path of every file
    ``atomic_path`` puts in place, right after its rename is durable, in write order; removed on leaving the block
    (also on an error). An error of the callback is the writer's error (the file itself is in place)."""
    _observers.append(callback)
    try:
        yield
    finally:
        _observers.remove(callback)


@contextmanager
def atomic_path(path: Path | str) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is fsynced, renamed onto ``path``, and the
    directory fsynced (the rename is durable); then every ``on_written`` callback sees ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        # mkstemp makes 0600 (and writers such as safetensors may recreate the file): artifacts get the
        # permissions open() would give, set after the content is written
        normal_permissions(tmp_path)
        with open(tmp_path, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp_path, path)
        fsync_directory(path.parent)
        for callback in tuple(_observers):
            callback(path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def fsync_tree(root: Path | str) -> None:
    """fsync every file and folder under ``root`` (a staging folder about to be renamed into place)."""
    root = Path(root)
    for path in sorted(root.rglob("*")):
        if path.is_file():
            with open(path, "rb") as fh:
                os.fsync(fh.fileno())
        elif path.is_dir():
            fsync_directory(path)
    fsync_directory(root)


def fsync_directory(directory: Path | str) -> None:
    """Flush ``directory``'s entries to disk, so that a rename into it survives a power cut (POSIX only)."""
    if os.name != "posix":
        return
    fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def exclusive_lock(path: Path, blocking: bool = True) -> Iterator[bool]:
    """Hold an exclusive advisory lock on ``path`` (created if needed) across processes; POSIX only.

    Yields True while the lock is held; with ``blocking=False`` it yields False at once when another process
    holds it (the body then runs without the lock, and should skip its work).
    """
    try:
        import fcntl
    except ImportError:  # Windows: no lock; a stage time of methods trained side by side may be lost there
        yield True
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX if blocking else fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def write_text(path: Path | str, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_bytes(path: Path | str, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_json(path: Path | str, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def read_json(path: Path | str) -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"{path} does not exist; run the stage that writes it first") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{path} is corrupt ({exc}); delete it and rerun the stage that writes it") from None


def read_csv(path: Path | str, columns: tuple[str, ...], fix: str = "") -> list[dict[str, str]]:
    """The rows of a CSV file whose header holds ``columns``; a one-line ``DataError`` (ending in ``fix``) if
    it does not. Raises ``FileNotFoundError`` for a missing file (the caller knows what it should have been)."""
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in columns if c not in (reader.fieldnames or [])]
        if missing:
            raise DataError(f"{path} lacks column(s) {', '.join(missing)}{fix}")
        return list(reader)


def sha256_file(path: Path | str) -> str:
    """The hex sha256 of the file at ``path``, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def save_arrays(path: Path | str, arrays: dict[str, np.ndarray]) -> None:
    """Write named numpy arrays as ``.npz`` atomically (no pickled objects)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)


def load_arrays(path: Path | str) -> dict[str, np.ndarray]:
    """Read an ``.npz`` written by ``save_arrays``; refuses pickled content."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise DataError(f"{path} does not exist; run the stage that writes it first") from None
    except Exception as exc:  # zipfile.BadZipFile, ValueError, OSError, EOFError
        raise DataError(f"{path} is truncated or corrupt ({type(exc).__name__}); delete it and rerun") from None


def save_tensors(path: Path | str, tensors: dict[str, Any], metadata: dict[str, str] | None = None) -> None:
    """Write a dict of torch tensors with safetensors, atomically."""
    from safetensors.torch import save_file

    contiguous = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
    with atomic_path(path) as tmp:
        save_file(contiguous, str(tmp), metadata=metadata)


@contextmanager
def _reading_safetensors(path: Path) -> Iterator[None]:
    """A missing, truncated or corrupt safetensors file at ``path`` becomes a one-line ``DataError``."""
    if not path.is_file():
        raise DataError(f"{path} does not exist; run the stage that writes it first")
    try:
        yield
    except Exception as exc:
        raise DataError(f"{path} is truncated or corrupt ({type(exc).__name__}); delete it and rerun") from None


def load_tensors(path: Path | str, device: str = "cpu") -> dict[str, Any]:
    """Read a safetensors file; a truncated or corrupt file is a one-line ``DataError``."""
    from safetensors.torch import load_file

    path = Path(path)
    with _reading_safetensors(path):
        return load_file(str(path), device=device)


def load_metadata(path: Path | str) -> dict[str, str]:
    """The string metadata of a safetensors file's header (no tensors read); corrupt = one-line ``DataError``."""
    from safetensors import safe_open

    path = Path(path)
    with _reading_safetensors(path), safe_open(str(path), framework="pt") as fh:
        return dict(fh.metadata() or {})


def installed_versions(names: Iterable[str]) -> dict[str, str]:
    """The installed version of each package of ``names`` ("not installed" where it is not), for manifests."""
    versions = {}
    for name in names:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


@contextmanager
def environment(values: Mapping[str, str]) -> Iterator[None]:
    """Set the environment variables ``values`` for the block, then restore each one (unset where it was unset)."""
    previous = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, value in previous.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
