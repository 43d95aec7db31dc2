"""The Ray executor (``run.executor = ray``) on a real local Ray: the same bytes as the local executor, a task
whose worker dies is retried from its checkpoint (in the run directory, or in a ``run.storage`` copy), bad
addresses and failing stages are one line.

One Ray cluster (two nodes of 1 CPU on loopback, started by the ``ray_cluster`` fixture, shut down after the
module) serves every test; the sweep is the smoke preset cut to two clients, one downstream task and two methods
(fedavg: a pretraining and a train task that waits for it; raw: a train task alone). ``-m "not ray"`` skips the
module; so does a missing Ray.
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

from fdrl import execution, pipeline  # noqa: E402
from fdrl.cli import main  # noqa: E402
from fdrl.config import load_config  # noqa: E402
from fdrl.errors import ConfigError, DataError, TrainingError  # noqa: E402
from fdrl.io import read_json  # noqa: E402
from fdrl.layout import RunLayout  # noqa: E402
from fdrl.progress import RecordingProgress  # noqa: E402

pytestmark = pytest.mark.ray

TASKS = ("reach-v3", "drawer-close-v3")
SWEEP = ["run.tasks=reach-v3,drawer-close-v3", "rl.tasks=reach-v3", "run.methods=fedavg,raw"]
OUTPUTS = ("pretrain/fedavg/**/*", "rl/*/checkpoint.safetensors", "rl/*/*/seed0/results.csv")
"""Every file the stages write that the results depend on (not timings, logs or the report's HTML)."""


def files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes()
            for pattern in OUTPUTS for p in sorted(root.glob(pattern)) if p.is_file()}


def run_dir(root: Path, small_datasets) -> RunLayout:
    """A run directory holding the session's datasets (collection is then skipped: the same data for every run)."""
    source, _ = small_datasets
    for task in TASKS:
        shutil.copytree(source.dataset(task), root / "data" / task)
    return RunLayout(root)


@pytest.fixture(scope="module")
def ray_cluster():
    """Two Ray nodes of 1 CPU each on this machine (``ray.cluster_utils.Cluster``: two real raylets) for this
    module, this process connected as the driver; yields the head's GCS address (``run.address``)."""
    from ray.cluster_utils import Cluster

    os.environ.setdefault("RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO", "0")  # (as fdrl.ray_executor: no FutureWarning)
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "num_gpus": 0, "include_dashboard": False})
    try:
        cluster.add_node(num_cpus=1, num_gpus=0)
        ray.init(address=cluster.address, logging_level=logging.ERROR, log_to_driver=False)
        cluster.wait_for_nodes()
        assert sum(node["Alive"] for node in ray.nodes()) == 2
        yield cluster.address
    finally:
        ray.shutdown()
        cluster.shutdown()


@pytest.fixture(scope="module")
def reference(tmp_path_factory, small_datasets):
    """The sweep's outputs with the local executor."""
    config = load_config("smoke", SWEEP)
    layout = run_dir(tmp_path_factory.mktemp("local"), small_datasets)
    pipeline.prepare_run_dir(config, layout.root)
    assert execution.run_pretraining(config, layout, "fedavg")
    assert [did for _, did, _ in execution.run_training(config, layout, ["fedavg", "raw"])] == [True, True]
    return files(layout.root)


@pytest.mark.slow
def test_ray_run_equals_the_local_executor(ray_cluster, reference, small_datasets, tmp_path, capsys):
    out = run_dir(tmp_path / "ray", small_datasets).root
    args = ["run", "--preset", "smoke", *(a for s in SWEEP for a in ("--set", s)), "--out", str(out)]
    assert main([*args, "--executor", "ray", "--address", ray_cluster]) == 0
    printed = capsys.readouterr().out
    for stage in ("pretrain/fedavg", "train/fedavg", "train/raw"):
        assert f"{stage}: done in" in printed  # each task's finish reached the CLI
    assert "train raw" in printed and "300/300" in printed  # and the tasks' own progress bars
    got = files(out)
    assert got.keys() == reference.keys() and len(got) >= 8
    assert [k for k in reference if got[k] != reference[k]] == []
    stored = load_config(file=out / "config.toml")
    assert (stored.run.executor, stored.run.address) == ("ray", ray_cluster)
    # the local executor may take the run over (an execution key): it finds every stage complete
    assert main([*args, "--executor", "local"]) == 0
    printed = capsys.readouterr().out
    for stage in ("collect", "pretrain/fedavg", "train/fedavg", "train/raw"):
        assert f"{stage}: already complete" in printed


@pytest.mark.slow
def test_a_ray_run_on_a_storage_uri_equals_the_local_executor(ray_cluster, reference, small_datasets, tmp_path,
                                                              capsys):
    out = run_dir(tmp_path / "ray", small_datasets).root
    store = tmp_path / "store"
    args = ["run", "--preset", "smoke", *(a for s in SWEEP for a in ("--set", s)), "--out", str(out)]
    assert main([*args, "--executor", "ray", "--address", ray_cluster, "--storage", f"file://{store}"]) == 0
    printed = capsys.readouterr().out
    for stage in ("pretrain/fedavg", "train/fedavg", "train/raw"):
        assert f"{stage}: done in" in printed
    for root in (out, store):  # the run directory (downloaded back) and the storage copy the tasks wrote
        got = files(root)
        assert got.keys() == reference.keys() and [k for k in reference if got[k] != reference[k]] == []
    assert {"pretrain/fedavg", "train/fedavg", "train/raw"} <= set(read_json(out / "stages" / "timing.json"))
    assert (out / "report" / "index.html").is_file() and not (store / "report").exists()  # the driver's own
    assert load_config(file=out / "config.toml").run.storage == f"file://{store}"


@pytest.mark.slow
@pytest.mark.parametrize("storage", [False, True], ids=["shared-run-dir", "storage-uri"])
def test_a_task_whose_worker_dies_is_retried_from_its_checkpoint(ray_cluster, reference, small_datasets, tmp_path,
                                                                 storage):
    """With ``run.storage`` the retried task resumes from the storage copy of its checkpoint (its scratch
    directory on the node is new) and no task wrote into the run directory."""
    import cloudpickle

    from fdrl.ray_executor import run_stages
    from tests import ray_faults

    cloudpickle.register_pickle_by_value(ray_faults)  # Ray workers cannot import the tests package
    storage_keys = [f'run.storage="file://{tmp_path}/store"'] if storage else []
    config = load_config("smoke", [*SWEEP, "run.executor=ray", "rl.checkpoint_every=100", *storage_keys])
    layout = run_dir(tmp_path / "ray", small_datasets)
    pipeline.prepare_run_dir(config, layout.root)
    markers = tmp_path / "markers"
    markers.mkdir()
    stages = {kind: ray_faults.LogsWhere(ray_faults.DiesOnce(stage, kind, markers), kind, markers, layout.root)
              for kind, stage in (("pretrain", pipeline.pretrain_stage), ("train", pipeline.train_stage))}
    done = list(run_stages(config, layout, ["fedavg"], ["fedavg", "raw"], RecordingProgress(), stages))
    assert sorted((stage, did) for stage, did, _ in done) == [("pretrain/fedavg", True), ("train/fedavg", True),
                                                             ("train/raw", True)]
    assert sorted(p.name for p in markers.glob("*.died")) == ["pretrain-fedavg.died", "train-fedavg.died",
                                                             "train-raw.died"]
    attempts = (markers / "attempts.log").read_text().splitlines()
    assert sorted(attempts) == sorted(f"{s} {a}" for s in ("pretrain/fedavg", "train/fedavg", "train/raw")
                                      for a in ("fresh", "resumed"))
    got = files(layout.root)
    assert got.keys() == reference.keys()
    assert [k for k in reference if got[k] != reference[k]] == []
    where = sorted(line.split() for line in (markers / "where.log").read_text().splitlines())
    assert [stage for stage, _, _ in where] == ["pretrain/fedavg", "train/fedavg", "train/raw"]
    if not storage:
        assert all(Path(root) == layout.root for _, root, _ in where)
        return
    for stage, root, held in where:  # each finished in a scratch directory, the run directory lacking its outputs
        assert Path(root).name == stage.replace("/", "-") and Path(root).parent.name.startswith("fdrl-scratch-")
        assert not Path(root).is_relative_to(layout.root) and held == "0" and not Path(root).exists()
    assert files(tmp_path / "store") == got


def test_a_worker_dying_on_every_try_stops_with_one_line_and_keeps_the_checkpoint(ray_cluster, tmp_path):
    import cloudpickle

    from fdrl.ray_executor import run_stages
    from tests import ray_faults

    cloudpickle.register_pickle_by_value(ray_faults)
    config = load_config("smoke", ["run.tasks=reach-v3", "run.executor=ray", "rl.checkpoint_every=100",
                                   "run.task_retries=0"])
    layout = RunLayout(tmp_path / "run")
    markers = tmp_path / "markers"
    markers.mkdir()
    stages = {"train": ray_faults.DiesOnce(pipeline.train_stage, "train", markers)}
    with pytest.raises(TrainingError, match="train/raw died 1 time") as error:
        list(run_stages(config, layout, [], ["raw"], RecordingProgress(), stages))
    assert "\n" not in str(error.value) and "rerun to resume" in str(error.value)
    assert (markers / "attempts.log").read_text() == "train/raw fresh\n"  # not retried
    assert ray_faults.checkpoint_of(layout, "train", "raw").is_file()  # what a rerun resumes from


def test_a_stage_error_in_a_task_is_its_one_line_error(ray_cluster, tmp_path):
    config = load_config("smoke", ["run.tasks=reach-v3", "run.executor=ray"])
    with pytest.raises(DataError, match="fdrl pretrain --method fdrl") as error:  # no encoders: never pretrained
        execution.run_training(config, RunLayout(tmp_path), ["raw", "fdrl"])
    assert "\n" not in str(error.value)


def test_the_flower_engine_inside_a_ray_task_is_refused_in_one_line(ray_cluster, tmp_path):
    config = load_config("smoke", ["run.tasks=reach-v3", "run.executor=ray", "federation.engine=flower"])
    with pytest.raises(ConfigError, match="use --engine embedded with --executor ray"):
        execution.run_pretraining(config, RunLayout(tmp_path), "fdrl")
    assert not (tmp_path / "pretrain").exists()


@pytest.fixture
def closed_port():
    """A port bound here but never listening, held through the test: connections are refused, and no other process
    can take the port meanwhile."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        yield s.getsockname()[1]


@pytest.mark.parametrize(("address", "says"), [
    ("127.0.0.1:CLOSED", "no Ray cluster answers at run.address 127.0.0.1:"),  # a closed port, drawn in the test
    ("head-node", "is not auto or HOST:PORT"),
    ("10.0.0.5:99999", "is not auto or HOST:PORT"),
])
def test_a_bad_address_is_one_line_before_anything_is_written(tmp_path, capsys, closed_port, address, says):
    # the port is drawn here, not in the parameter list: pytest-xdist's workers must collect the same test ids
    address = address.replace("CLOSED", str(closed_port))
    out = tmp_path / "run"
    rc = main(["run", "--preset", "smoke", "--set", "run.tasks=reach-v3", "--out", str(out), "--executor", "ray",
               "--address", address])
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert says in lines[0] and "--address" in lines[0]
    assert not out.exists()
