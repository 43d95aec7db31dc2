"""The pretrain and train stages as Ray tasks (``run.executor = ray``), on a local Ray or an existing cluster.

Each method's pretraining (all its seeds: one batched job, ``federation.pretrain_per_seed``) and each method's
training (all its agents: one batched trainer) is one Ray task with a CPU/GPU request; a method's train task takes
its pretrain task's result as an argument, so Ray starts it when that pretraining is done and the other methods'
tasks run meanwhile. The tasks run the pipeline's stages themselves (``fdrl.pipeline.pretrain_stage`` and
``train_stage``): on the run directory, which every node must then see at the same path (a shared filesystem,
checked by ``check_nodes_read``), or, with ``run.storage`` set to a pyarrow filesystem URI (``s3://...``), each
in a node-local scratch copy of the run directory's copy on that storage (``fdrl.storage``: the driver uploads the
run directory first, a task uploads every file as it is written, the driver downloads each finished stage's files
back). A task whose worker or node dies is retried by Ray (``max_retries = run.task_retries``) and resumes from
the stage's last checkpoint in the run directory (or the storage); an error the stage raises is not retried (it
would repeat) and stops the run with its one-line message. Results equal the local executor's byte for byte: each
task is the same deterministic stage on the same files.

Progress calls of the tasks reach the caller's ``Progress`` through a Ray queue (``fdrl.workers.reporting`` and
``Relay``, as for local worker processes), and so do their TensorBoard scalars where the caller mirrors them
(``--track``: W&B).
"""

from __future__ import annotations

import logging
import os
import socket
import tempfile
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Any

from fdrl import live
from fdrl.config import Config
from fdrl.errors import ConfigError, FdrlError, TrainingError
from fdrl.layout import RunLayout
from fdrl.pipeline import pretrain_stage, train_stage
from fdrl.progress import NULL_PROGRESS, Progress
from fdrl.storage import ScratchStage, Storage, open_storage, pull_run, pull_stage, push
from fdrl.workers import Relay, reporting, timed_stage, usable_cores

StageFn = Callable[[Config, RunLayout, str, Progress], bool]
"""``pipeline.pretrain_stage`` or ``train_stage`` (or a test's wrapper of one): one method's stage."""

RAY_MISSING = "run.executor = ray needs Ray: pip install 'fdrl[ray]' (or use --executor local)"


def _import_ray():
    try:
        import ray
    except ModuleNotFoundError:
        raise ConfigError(RAY_MISSING) from None
    return ray


def parse_address(address: str) -> tuple[str, int] | None:
    """``(host, port)`` of ``run.address`` HOST:PORT (``ray://`` allowed), None for empty or ``auto``; else a
    one-line ``ConfigError``."""
    if address in ("", "auto"):
        return None
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not (port.isascii() and port.isdigit()) or not 0 < int(port) < 65536:
        raise ConfigError(f"run.address = {address!r} is not auto or HOST:PORT (e.g. 10.0.0.5:6379, as `ray start "
                          f"--head` prints it); fix --address")
    return host.strip("[]"), int(port)


def check_address(address: str, timeout_s: float = 5.0) -> None:
    """A one-line ``ConfigError`` if nothing listens at ``run.address`` (before Ray would retry for a minute)."""
    target = parse_address(address)
    if target is None:
        return
    try:
        with socket.create_connection(target, timeout=timeout_s):
            pass
    except (OSError, ValueError) as exc:  # ValueError: a host name IDNA cannot encode (UnicodeError), a NUL
        reason = getattr(exc, "strerror", None) or type(exc).__name__
        shown = address if address.isprintable() else repr(address)
        raise ConfigError(f"no Ray cluster answers at run.address {shown} ({reason}); start one with `ray start "
                          f"--head --port {target[1]}` on that host, or check --address") from None


@contextmanager
def ray_session(config: Config) -> Iterator[None]:
    """Ray connected for the stages: the caller's connection if ``ray.init`` already ran, else the cluster at
    ``run.address`` (disconnected afterwards) or, for an empty address, a local Ray of one CPU per usable core
    and this machine's GPUs, in a temporary directory, shut down afterwards. A bad ``run.address`` or
    ``run.storage`` is a one-line ``ConfigError`` first."""
    ray = _import_ray()
    check_address(config.run.address)
    if config.run.storage:
        open_storage(config.run.storage)
    if ray.is_initialized():
        yield
        return
    quiet = {"include_dashboard": False, "logging_level": logging.ERROR, "log_to_driver": False}
    # Ray's coming handling of tasks that request no GPU (CUDA_VISIBLE_DEVICES left alone), as Flower's simulation
    # engine sets it, which also silences Ray's FutureWarning; each task requests the GPU it uses (task_resources)
    os.environ.setdefault("RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO", "0")
    with tempfile.TemporaryDirectory(prefix="fdrl-ray-", dir="/tmp") as tmp:  # (short paths)
        try:
            if config.run.address:
                del quiet["include_dashboard"]  # (a setting of the cluster, not of a driver)
                ray.init(address=config.run.address, **quiet)
            else:
                import torch

                # more CPUs than the machine has would hang Ray (as in the Flower simulation engine)
                ray.init(num_cpus=usable_cores(), num_gpus=torch.cuda.device_count(), _temp_dir=tmp, **quiet)
        except ConnectionError as exc:
            raise ConfigError(f"cannot connect to the Ray cluster at run.address {config.run.address or 'auto'} "
                              f"({str(exc).splitlines()[0]}); start one with `ray start --head`") from None
        try:
            yield
        finally:
            ray.shutdown()


def task_resources(config: Config) -> dict[str, float]:
    """One task's request: ``run.torch_threads`` CPUs (at least 1, at most the largest node's, or Ray would wait
    forever) and one GPU for ``run.device = cuda``, or for ``auto`` on a cluster that has GPUs."""
    ray = _import_ray()
    nodes = [node["Resources"] for node in ray.nodes() if node["Alive"]]
    most_cpus = max((int(r.get("CPU", 0)) for r in nodes), default=1)
    gpus = sum(r.get("GPU", 0) for r in nodes)
    if config.run.device == "cuda" and not gpus:
        raise ConfigError("run.device = cuda but the Ray cluster has no GPU; use --device auto or cpu, or add a GPU "
                          "node (`ray start --address HEAD:PORT --num-gpus 1`)")
    wants_gpu = config.run.device == "cuda" or (config.run.device == "auto" and gpus > 0)
    return {"num_cpus": max(1, min(max(1, config.run.torch_threads), most_cpus)), "num_gpus": 1 if wants_gpu else 0}


def check_nodes_read(store: Storage, problem: str, fix: str) -> None:
    """A one-line ``ConfigError`` (``Ray node ADDRESS {problem} (why); {fix}``) if a Ray node with CPUs cannot read
    ``store``: a tiny task pinned to each such node reads a token file this process writes there (and removes)."""
    ray = _import_ray()
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    token = uuid.uuid4().hex
    rel = f".ray-probe-{token}"
    store.put_text(rel, token)
    try:
        nodes = [n for n in ray.nodes() if n["Alive"] and n["Resources"].get("CPU", 0) > 0]
        probe = ray.remote(num_cpus=0, max_retries=0)(_reads)
        seen = ray.get([probe.options(scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False))
                        .remote(store.uri, rel) for n in nodes])
    finally:
        store.delete(rel)
    for node, text in zip(nodes, seen, strict=True):
        if text != token:
            raise ConfigError(f"Ray node {node['NodeManagerAddress']} {problem} ({text}); {fix}")


def _reads(uri: str, rel: str) -> str:
    """The token file ``rel`` of the storage ``uri`` as this node reads it, else why not."""
    try:
        return Storage(uri).read_text(rel)
    except FileNotFoundError:
        return "the probe file written by the driver is not there"
    except (OSError, ValueError, FdrlError) as exc:
        return str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__


def _stage_task(stage: StageFn, config: Config, layout: RunLayout, method: str, events, threads: int,
                mirror: bool, _after: Any = None) -> tuple[bool, float]:
    """In a Ray worker: one method's stage with ``threads`` torch threads, progress (and with ``mirror`` every
    TensorBoard scalar) through ``events``; ``_after`` is the result of the task this one waits for (Ray resolves
    it before the call)."""
    import torch

    torch.set_num_threads(threads)
    with reporting(events, mirror) as progress:
        return timed_stage(progress, stage, config, layout, method)


def run_stages(config: Config, layout: RunLayout, pretrain: Sequence[str], train: Sequence[str],
               progress: Progress = NULL_PROGRESS, stages: Mapping[str, StageFn] | None = None,
               ) -> Iterator[tuple[str, bool, float]]:
    """Pretrain every method of ``pretrain`` and train every method of ``train`` as Ray tasks (in a
    ``ray_session``); yields ``(stage, did work, wall seconds)`` as each task finishes, ``stage`` being
    ``pretrain/<method>`` or ``train/<method>``.

    ``train/<m>`` waits for ``pretrain/<m>`` where both are asked for. The first failing task's error is raised
    (an ``FdrlError`` as itself, a worker that died more than ``run.task_retries`` times as a ``TrainingError``)
    after the other tasks are cancelled; a rerun resumes each stage from its own checkpoints. With ``run.storage``
    the run directory is pushed there first, and each finished task's files (at the end, also after a failure,
    everything the tasks wrote) are pulled back before its stage is yielded. ``stages`` replaces the pipeline's stage
    functions (tests wrap them to inject faults).
    """
    ray = _import_ray()
    from ray.util.queue import Queue

    if config.federation.engine == "flower" and pretrain:
        raise ConfigError("run.executor = ray runs each pretraining as a Ray task; federation.engine = flower would "
                          "start a Ray of its own inside it: use --engine embedded with --executor ray")
    stages = dict(stages or {"pretrain": pretrain_stage, "train": train_stage})
    layout = RunLayout(layout.root.resolve())  # a worker's working directory is not ours
    store = open_storage(config.run.storage) if config.run.storage else None
    several_nodes = config.run.address or sum(node["Alive"] for node in ray.nodes()) > 1  # (a local Ray: here)
    if store is not None:  # the tasks work in scratch copies of the storage's run directory (fdrl.storage)
        if several_nodes:
            check_nodes_read(store, f"cannot read run.storage {store.uri}", "set the storage's credentials on every "
                             "node, or use a storage every node reaches (a file:// path only where every node mounts "
                             "it), then fix --storage")
        push(layout, store)
        token = uuid.uuid4().hex[:12]
        stages = {kind: ScratchStage(stage, kind, store.uri, token) for kind, stage in stages.items()}
    elif several_nodes:
        layout.root.mkdir(parents=True, exist_ok=True)
        check_nodes_read(Storage(str(layout.root)), f"does not see the run directory {layout.root}", "put it on a "
                         "filesystem every node mounts at the same path, or give --storage URI (s3://bucket/prefix; "
                         "run.storage)")
    resources = task_resources(config)
    threads = config.run.torch_threads or int(resources["num_cpus"])
    mirror = live.mirrored()  # (--track: the tasks relay their TensorBoard scalars to this process's W&B run)
    events = Queue(actor_options={"num_cpus": 0})
    relay = Relay(events, progress)

    task = ray.remote(max_retries=config.run.task_retries, retry_exceptions=False, **resources)(_stage_task)

    def submit(kind: str, method: str, after: Any = None):
        return task.options(name=f"fdrl {kind}/{method}").remote(stages[kind], config, layout, method, events,
                                                                threads, mirror, after)

    names: dict[Any, str] = {}
    pretrained = {}
    for method in pretrain:
        pretrained[method] = submit("pretrain", method)
        names[pretrained[method]] = f"pretrain/{method}"
    for method in train:
        names[submit("train", method, pretrained.get(method))] = f"train/{method}"
    pending, clean = list(names), False
    try:
        while pending:
            (ref,), pending = ray.wait(pending, num_returns=1)
            did, seconds = _result(ray, ref, names[ref], config.run.task_retries)
            if store is not None:
                pull_stage(layout, store, names[ref])
            yield names[ref], did, seconds
        clean = True
    finally:
        for ref in pending:  # after a failure (or a caller that stopped early): stop the rest
            ray.cancel(ref, force=True)
        if store is not None:  # also what failed or stopped tasks checkpointed, for a rerun with either executor
            pull_run(layout, store, names.values())
        relay.stop(clean)  # (every task returned after its last put)
        events.shutdown()


def _result(ray, ref, name: str, retries: int) -> tuple[bool, float]:
    """A finished task's ``(did work, seconds)``; its error as a one-line ``FdrlError`` where it is one, a worker
    or node that died on every try as a ``TrainingError``."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as exc:
        if isinstance(exc.cause, FdrlError):
            raise exc.cause from None
        raise
    except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError, ray.exceptions.OutOfMemoryError) as exc:
        raise TrainingError(f"the Ray worker running {name} died {retries + 1} time(s) ({type(exc).__name__}); "
                            f"rerun to resume it from its last checkpoint, or raise run.task_retries") from None
