"""The run directory's copy on a pyarrow filesystem (``run.storage``), for Ray tasks on nodes that share no disk.

The driver ``push``es the run directory to the storage, each task (``ScratchStage``) runs its stage in a node-local
scratch copy and uploads every file the moment ``fdrl.io.atomic_path`` puts it in place (``fdrl.io.on_written``),
and the driver ``pull``s each finished stage's files back; a file moves when the other side lacks it or holds
another version (size or mtime, rsync's quick check); task stage times come back through ``merge_times``. What
moves when, who is the authority on a resume, and the cost: ``docs/scaling.md`` (a Ray cluster).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import uuid
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fdrl import live
from fdrl.errors import ConfigError, DataError
from fdrl.io import atomic_path, exclusive_lock, on_written, read_json, write_json, write_text
from fdrl.layout import RunLayout

OBJECT_STORES = frozenset({"s3", "gcs", "abfs"})
"""pyarrow filesystems whose uploads appear whole or not at all (no temporary name needed)."""
SHARED = ("stages/timing.json", "stages/cost.json")
"""Files every stage adds to: the run directory's copy is the authority, a task never uploads them."""
DRIVER = ("config.toml", "stages/invocations.json")
"""Files only the driver writes (``fdrl.pipeline.prepare_run_dir``): never downloaded into the run directory."""
TASK_TIMES = "stages/tasks"
PUSHED = ("config.toml", "data", "stages", "pretrain", "rl")
"""What the driver uploads before the tasks (report/ and tensorboard/ are the driver's own)."""
TRANSFER_CHUNK = 1 << 22


def _pyarrow_fs():
    try:
        import pyarrow.fs
    except ModuleNotFoundError:
        raise ConfigError("run.storage needs pyarrow: pip install 'fdrl[ray]' (or leave --storage empty)") from None
    return pyarrow.fs


def stage_inputs(kind: str, method: str) -> tuple[str, ...]:
    """What a ``kind`` (pretrain or train) task of ``method`` downloads into its scratch directory."""
    inputs = ("config.toml", "data", "stages", f"pretrain/{method}")
    return (*inputs, f"rl/{method}") if kind == "train" else inputs


def stage_outputs(kind: str, method: str) -> tuple[str, ...]:
    """Every file a ``kind`` task of ``method`` writes (``fdrl.layout``), as storage prefixes."""
    if kind == "pretrain":
        return f"pretrain/{method}", f"stages/pretrain-{method}.done", f"tensorboard/pretrain/{method}"
    return f"rl/{method}", f"stages/train-{method}.done", f"tensorboard/rl/{method}"


class Storage:
    """A pyarrow filesystem URI holding one run directory's files under the same relative paths (``rel``: POSIX,
    relative to the run directory). Pickles as its URI (a Ray task opens it again on its node)."""

    def __init__(self, uri: str) -> None:
        self.uri = uri
        fs = _pyarrow_fs()
        try:
            self.fs, base = fs.FileSystem.from_uri(uri)
        except (OSError, ValueError) as exc:
            raise _unusable(uri, exc) from None
        self.base = base.rstrip("/")
        self.atomic_puts = self.fs.type_name in OBJECT_STORES

    def __reduce__(self):
        return type(self), (self.uri,)

    def path(self, rel: str) -> str:
        return f"{self.base}/{rel}"

    def check(self) -> None:
        """A one-line ``ConfigError`` unless a file can be written and deleted under the URI (credentials, bucket,
        permissions), before anything is uploaded."""
        probe = self.path(f".fdrl-probe-{uuid.uuid4().hex}")
        try:
            if not self.atomic_puts:
                self.fs.create_dir(self.base, recursive=True)
            with self.fs.open_output_stream(probe) as out:
                out.write(b"fdrl")
            self.fs.delete_file(probe)
        except (OSError, ValueError) as exc:
            raise _unusable(self.uri, exc) from None

    def files(self, prefixes: Iterable[str]) -> dict[str, Any]:
        """``rel -> pyarrow FileInfo`` of every file under (or equal to) each prefix; dotfiles left out."""
        fs = _pyarrow_fs()
        found = {}
        for prefix in prefixes:
            info = self.fs.get_file_info(self.path(prefix))
            if info.type == fs.FileType.File:
                infos = [info]
            elif info.type == fs.FileType.Directory:
                infos = self.fs.get_file_info(fs.FileSelector(self.path(prefix), recursive=True))
            else:
                continue
            for entry in infos:
                rel = entry.path[len(self.base) + 1:]
                if entry.type == fs.FileType.File and not _hidden(rel):
                    found[rel] = entry
        return found

    def upload(self, local: Path, rel: str) -> int | None:
        """Put the local file ``local`` at ``rel`` (whole or not at all); returns the copy's mtime in ns (None
        where the filesystem has none)."""
        target = self.path(rel)
        parent = target.rpartition("/")[0]
        staging = target if self.atomic_puts else f"{parent}/.{uuid.uuid4().hex}.tmp"
        try:
            if not self.atomic_puts:
                self.fs.create_dir(parent, recursive=True)
            with open(local, "rb") as src, self.fs.open_output_stream(staging) as out:
                while chunk := src.read(TRANSFER_CHUNK):
                    out.write(chunk)
            if staging != target:
                self.fs.move(staging, target)
            return self.fs.get_file_info(target).mtime_ns
        except OSError as exc:
            raise DataError(f"uploading {rel} to run.storage {self.uri} failed ({_first_line(exc)}); check the "
                            f"storage and its credentials, then rerun to resume") from None

    def download(self, rel: str, local: Path, mtime_ns: int | None) -> None:
        """Put the storage's ``rel`` at ``local`` (atomically), with the storage copy's mtime."""
        try:
            with atomic_path(local) as tmp, self.fs.open_input_stream(self.path(rel)) as src, open(tmp, "wb") as out:
                while chunk := src.read(TRANSFER_CHUNK):
                    out.write(chunk)
        except OSError as exc:
            raise DataError(f"downloading {rel} from run.storage {self.uri} failed ({_first_line(exc)}); check the "
                            f"storage and its credentials, then rerun") from None
        if mtime_ns is not None:
            os.utime(local, ns=(mtime_ns, mtime_ns))

    def read_text(self, rel: str) -> str:
        with self.fs.open_input_stream(self.path(rel)) as src:
            return src.read().decode()

    def put_text(self, rel: str, text: str) -> None:
        """Upload ``text`` as the storage's file ``rel`` (through a local temporary file)."""
        with tempfile.TemporaryDirectory(prefix="fdrl-storage-") as tmp:
            local = Path(tmp) / "file"
            write_text(local, text)
            self.upload(local, rel)

    def delete(self, rel: str) -> None:
        self.fs.delete_file(self.path(rel))


def check_uri_form(uri: str) -> None:
    """A one-line ``ConfigError`` unless ``run.storage`` is an absolute path or has a scheme (no filesystem is
    opened: ``open_storage`` then finds whether pyarrow knows the scheme and the place can be written)."""
    if "://" not in uri and not Path(uri).is_absolute():
        raise ConfigError(f"run.storage = {uri!r} is neither an absolute path nor a filesystem URI; fix --storage "
                          f"(e.g. s3://bucket/prefix or file:///abs/path)")


def open_storage(uri: str) -> Storage:
    """``run.storage`` opened and checked (writable): a one-line ``ConfigError`` naming it and the fix if not."""
    check_uri_form(uri)
    storage = Storage(uri)
    storage.check()
    return storage


def _unusable(uri: str, exc: Exception) -> ConfigError:
    return ConfigError(f"run.storage = {uri!r} cannot be used ({_first_line(exc)}); fix --storage: a pyarrow "
                       f"filesystem URI (s3://bucket/prefix, gs://bucket/prefix, hdfs://host/path, file:///abs/path) "
                       f"that exists, with its credentials set on this machine and every Ray node")


def _first_line(exc: Exception) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _hidden(rel: str) -> bool:
    """Lock files, temporary files and probes (every name starting with a dot) stay where they are."""
    return any(part.startswith(".") for part in rel.split("/"))


def local_files(root: Path, prefixes: Iterable[str]) -> dict[str, Path]:
    """``rel -> path`` of every file under (or equal to) each prefix in the local directory ``root``."""
    found = {}
    for prefix in prefixes:
        top = root / prefix
        for path in ([top] if top.is_file() else sorted(top.rglob("*")) if top.is_dir() else []):
            rel = path.relative_to(root).as_posix()
            if path.is_file() and not _hidden(rel):
                found[rel] = path
    return found


def _same(path: Path, info: Any) -> bool:
    stat = path.stat()
    return stat.st_size == info.size and info.mtime_ns is not None and stat.st_mtime_ns == info.mtime_ns


def push(layout: RunLayout, storage: Storage, prefixes: Iterable[str] = PUSHED) -> list[str]:
    """Upload every local file the storage lacks or holds an older copy of (by mtime); the uploaded files take
    the storage copy's time. Returns the uploaded ``rel`` paths."""
    prefixes = tuple(prefixes)
    remote = storage.files(prefixes)
    sent = []
    for rel, path in local_files(layout.root, prefixes).items():
        info = remote.get(rel)
        if info is not None and (_same(path, info) or (info.mtime_ns or 0) >= path.stat().st_mtime_ns):
            continue
        mtime_ns = storage.upload(path, rel)
        if mtime_ns is not None:
            os.utime(path, ns=(mtime_ns, mtime_ns))
        sent.append(rel)
    return sent


def pull(layout: RunLayout, storage: Storage, prefixes: Iterable[str], skip: Iterable[str] = ()) -> list[str]:
    """Download every storage file under ``prefixes`` (but ``skip`` and what is under it) that the run directory
    lacks or holds another version of; returns the downloaded ``rel`` paths."""
    skip = tuple(skip)
    got = []
    for rel, info in storage.files(prefixes).items():
        if any(rel == s or rel.startswith(f"{s}/") for s in skip):
            continue
        local = layout.root / rel
        if local.is_file() and _same(local, info):
            continue
        storage.download(rel, local, info.mtime_ns)
        got.append(rel)
    return got


def pull_stage(layout: RunLayout, storage: Storage, stage: str) -> list[str]:
    """Download a finished task's files (``stage`` = ``<kind>/<method>``) and merge its stage times."""
    kind, method = stage.split("/")
    got = pull(layout, storage, stage_outputs(kind, method))
    merge_times(layout, storage, [stage])
    return got


def pull_run(layout: RunLayout, storage: Storage, stages: Iterable[str]) -> list[str]:
    """Download everything the tasks wrote (after the last task, or after a failure) and merge the times of
    ``stages``."""
    got = pull(layout, storage, ("pretrain", "rl", "stages", "tensorboard"), skip=(*SHARED, *DRIVER, TASK_TIMES))
    merge_times(layout, storage, stages)
    return got


def _times_rel(stage: str) -> str:
    return f"{TASK_TIMES}/{stage.replace('/', '-')}.json"


def merge_times(layout: RunLayout, storage: Storage, stages: Iterable[str]) -> None:
    """Put each task's entries of ``stages/timing.json`` and ``stages/cost.json`` (uploaded by ``ScratchStage``)
    into the run directory's files."""
    entries = {s: json.loads(storage.read_text(rel)) for s in stages if (rel := _times_rel(s)) in storage.files([rel])}
    if not entries:
        return
    directory = layout.root / "stages"
    with exclusive_lock(directory / ".timing.lock"):  # as fdrl.pipeline.record_stage_time
        for name in ("timing", "cost"):
            path = directory / f"{name}.json"
            table = read_json(path) if path.is_file() else {}
            for entry in entries.values():
                table.update(entry[name])
            write_json(path, table)


class _TreeSync:
    """Uploads the files under a local folder that changed since the last ``sync`` (size or mtime)."""

    def __init__(self, storage: Storage, root: Path, prefix: str) -> None:
        self.storage, self.root, self.prefix = storage, root, prefix
        self.sent: dict[str, tuple[int, int]] = {}

    def sync(self) -> None:
        for rel, path in local_files(self.root, [self.prefix]).items():
            stat = path.stat()
            if self.sent.get(rel) != (stat.st_size, stat.st_mtime_ns):
                self.storage.upload(path, rel)
                self.sent[rel] = (stat.st_size, stat.st_mtime_ns)


@dataclass
class ScratchStage:
    """A local stage function (``fdrl.pipeline.pretrain_stage`` / ``train_stage``) run in a node-local scratch copy
    of the storage's run directory, uploading each file as it is written (what a Ray task runs).

    The scratch directory is ``<temp>/fdrl-scratch-<token>/<kind>-<method>`` (``token``: one per ``run_stages``
    call): an attempt first clears what a dead attempt on the same node left there, and removes it when done."""

    stage: Callable[..., bool]
    kind: str
    uri: str
    token: str

    def scratch(self, method: str) -> Path:
        return Path(tempfile.gettempdir()) / f"fdrl-scratch-{self.token}" / f"{self.kind}-{method}"

    def __call__(self, config, layout: RunLayout, method: str, progress) -> bool:
        storage = Storage(self.uri)
        scratch = RunLayout(self.scratch(method))
        shutil.rmtree(scratch.root, ignore_errors=True)
        pull(scratch, storage, stage_inputs(self.kind, method), skip=(TASK_TIMES,))
        events = _TreeSync(storage, scratch.root, "tensorboard")
        try:
            try:
                with on_written(_uploader(storage, scratch.root, events)):
                    did = self.stage(config, scratch, method, progress)
            finally:
                live.close_all()  # this worker's TensorBoard writers (their folders are about to go)
            events.sync()
            stage = f"{self.kind}/{method}"
            storage.put_text(_times_rel(stage), json.dumps(_own_times(scratch, stage), sort_keys=True))
        finally:
            shutil.rmtree(scratch.root, ignore_errors=True)
            with contextlib.suppress(OSError):  # (other tasks on this node may still use it)
                scratch.root.parent.rmdir()
        return did


def _uploader(storage: Storage, root: Path, events: _TreeSync) -> Callable[[Path], None]:
    def upload(path: Path) -> None:
        try:
            rel = path.resolve().relative_to(root.resolve()).as_posix()
        except ValueError:  # not a file of this run
            return
        if rel not in SHARED:
            storage.upload(path, rel)
            events.sync()

    return upload


def _own_times(layout: RunLayout, stage: str) -> dict[str, dict]:
    """This stage's entries of the scratch directory's ``stages/timing.json`` and ``stages/cost.json``."""
    own: dict[str, dict] = {}
    for name in ("timing", "cost"):
        path = layout.root / "stages" / f"{name}.json"
        table = read_json(path) if path.is_file() else {}
        own[name] = {stage: table[stage]} if stage in table else {}
    return own

