"""Wall time of one sweep with the local executor against the Ray executor, same run, same data.

    python benchmarks/ray_overhead.py [--preset smoke|demo] [--set KEY=VALUE ...] [--repeats 1] [--rows local,started]

The datasets are collected once (not timed) and copied into a fresh run directory per measurement; each
measurement is ``fdrl.execution.run_all`` (pretrain, train, report; collection is then skipped). Rows:

- local: ``run.executor = local`` (method workers, ``rl.parallel_methods``; the baseline);
- ray, started for the run: ``run.executor = ray`` with an empty ``run.address``, so the run starts and stops a
  local Ray of one CPU per usable core (what `fdrl run --executor ray` does);
- ray, already running: the same, on a Ray this process started before the clock (a cluster that is up);
- ray + storage, already running: the same with ``run.storage = file://...`` (``fdrl.storage``: the run directory
  uploaded to the storage, each task in a scratch copy uploading every file as it is written, downloaded back).

Each row says whether its pretrained encoders, round states, checkpoints and results.csv files equal the first
run's byte for byte. Repeats alternate the order of the rows (the box is
shared: the median of each row is printed, and its ratio to local's median).
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from fdrl import execution, pipeline
from fdrl.config import load_config
from fdrl.layout import RunLayout
from fdrl.workers import usable_cores

OUTPUTS = ("pretrain/*/**/*.safetensors", "pretrain/*/**/state.npz", "rl/*/checkpoint.safetensors",
           "rl/*/*/seed*/results.csv")


def outputs(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes()
            for pattern in OUTPUTS for p in sorted(root.glob(pattern)) if p.is_file()}


def timed_run(config, data: Path, root: Path) -> tuple[float, dict[str, bytes]]:
    shutil.copytree(data, root / "data")
    layout = pipeline.prepare_run_dir(config, root)
    start = time.perf_counter()
    execution.run_all(config, layout)
    return time.perf_counter() - start, outputs(root)


def measure(name: str, local, on_ray, data: Path, root: Path, tmp: Path) -> tuple[float, dict[str, bytes]]:
    """One row's run: the local executor, the Ray executor starting its own Ray, or on a Ray already up (with a
    storage URI of its own for the storage row)."""
    import dataclasses

    import ray

    if name.startswith("local"):
        return timed_run(local, data, root)
    if name == "ray, started for the run":
        return timed_run(on_ray, data, root)
    if "storage" in name:
        on_ray = dataclasses.replace(on_ray, run=dataclasses.replace(on_ray.run, storage=f"file://{root}-store"))
    os.environ.setdefault("RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO", "0")
    ray.init(num_cpus=usable_cores(), num_gpus=0, include_dashboard=False, logging_level=logging.ERROR,
             log_to_driver=False, _temp_dir=str(tmp / "ray"))
    try:
        return timed_run(on_ray, data, root)
    finally:
        ray.shutdown()


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--preset", default="smoke")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--rows", default="local,started,running,storage",
                        help="comma list of the rows to time: local (always first), started, running, storage")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    local = load_config(args.preset, [*args.overrides, "run.executor=local"])
    on_ray = load_config(args.preset, [*args.overrides, "run.executor=ray"])
    names = {"local": "local (baseline)", "started": "ray, started for the run", "running": "ray, already running",
             "storage": "ray + storage, already running"}
    rows = {names[k]: [] for k in ("local", *[k for k in names if k != "local" and k in args.rows.split(",")])}
    same: dict[str, bool] = {}
    load = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="fdrl-ray-bench-", dir="/tmp") as tmp:
        tmp = Path(tmp)
        data_run = RunLayout(tmp / "collect")
        pipeline.prepare_run_dir(local, data_run.root)
        pipeline.collect(local, data_run)
        reference = None
        for repeat in range(args.repeats):
            order = list(rows) if repeat % 2 == 0 else list(rows)[::-1]  # the load drifts: alternate the order
            for name in order:
                root = tmp / f"run{repeat}-{list(rows).index(name)}"
                seconds, files = measure(name, local, on_ray, data_run.data, root, tmp)
                rows[name].append(seconds)
                reference = reference or files  # the first run's outputs: every other run must equal them
                same[name] = same.get(name, True) and files == reference
    base = statistics.median(rows["local (baseline)"])
    print(f"preset {args.preset} {' '.join(args.overrides)}: {len(local.run.methods)} methods x "
          f"{len(local.run.tasks)} tasks x {local.rl.seeds} seed(s), {local.rl.total_steps} RL steps, "
          f"{local.federation.rounds} rounds; {usable_cores()} usable cores, {args.repeats} repeat(s), "
          f"{len(reference)} output files compared with the first run's; load average before/after "
          f"{load[0]:.1f}/{os.getloadavg()[0]:.1f}")
    print(f"{'executor':<31} {'wall s (median)':>16} {'runs':>24} {'/ local':>8} {'same files':>11}")
    for name, times in rows.items():
        runs = ", ".join(f"{t:.1f}" for t in times)
        print(f"{name:<31} {statistics.median(times):>16.1f} {runs:>24} {statistics.median(times) / base:>7.2f}x "
              f"{'yes' if same[name] else 'NO':>11}")


if __name__ == "__main__":
    main()
