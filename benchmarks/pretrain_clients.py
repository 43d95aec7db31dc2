"""Pretraining cost against the number of clients: paper7 (7), mt10 (10), mt50 (50) at paper size, same run.

    nice python benchmarks/pretrain_clients.py --data runs/mt50-data/data [--sets paper7,mt10,mt50] [--rounds 2]

``--data`` holds the paper-sized client datasets (``benchmarks/mt50_experts.py`` collects all 50; a dataset depends
only on ``run.seed`` and its task, so these are the files ``fdrl collect`` writes for any set). Each set runs in its
own child process (so that its peak resident memory is its own): ``--rounds`` rounds of the embedded F-DRL runner
(``run_embedded``; ``representation.local_epochs`` = 20, batch 128: the paper's), one torch thread, one process
(``federation.embedded_workers`` = 1) and ``representation.compile`` = ``--compile``. Per set: the wall time of
each round, the peak RSS (``getrusage``), and, apart, the server's share of a round: the summaries' similarity
weights (eq 9-12) and the weighted average of the N encoders (eq 13), timed on the run's own shapes.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from pretrain_speed import Clock  # benchmarks/ is on the path of a script run from it

from fdrl.config import load_config
from fdrl.federation.aggregation import similarity_weights, weighted_average
from fdrl.federation.client import initial_global
from fdrl.federation.inprocess import run_embedded
from fdrl.pipeline import prepare_run_dir


def server_seconds(config, clients: int, repeats: int = 20) -> tuple[float, float]:
    """Median seconds of eq 9-12 on [N, m] summaries and of eq 13 over N encoders of the run's shapes."""
    params = initial_global(config)
    d = config.representation.latent_dim
    rng = np.random.default_rng(0)
    summaries = rng.normal(size=(clients, d * (d + 1) // 2))
    sets = [{k: v + rng.normal(size=v.shape).astype(v.dtype) for k, v in params.items()} for _ in range(clients)]
    weights = similarity_weights(summaries, config.federation.similarity_temperature, config.federation.uniform_mix)
    times = {"sim": [], "avg": []}
    for _ in range(repeats):
        start = time.perf_counter()
        similarity_weights(summaries, config.federation.similarity_temperature, config.federation.uniform_mix)
        times["sim"].append(time.perf_counter() - start)
        start = time.perf_counter()
        weighted_average(sets, weights)
        times["avg"].append(time.perf_counter() - start)
    return statistics.median(times["sim"]), statistics.median(times["avg"])


def one_set(task_set: str, data: Path, rounds: int, compile_mode: str) -> dict:
    torch.set_num_threads(1)
    config = load_config(None, [f"run.tasks={task_set}", f"federation.rounds={rounds}", "run.torch_threads=1",
                                "federation.embedded_workers=1", f"representation.compile={compile_mode}"])
    with tempfile.TemporaryDirectory(prefix="fdrl-clients-") as tmp:
        layout = prepare_run_dir(config, Path(tmp) / "run")
        for task in config.run.tasks:
            shutil.copytree(data / task, layout.dataset(task))
        clock = Clock()
        run_embedded(config, layout, "fdrl", "cpu", clock)
        rows = statistics.mean(json.loads((layout.dataset(t) / "manifest.json").read_text())["splits"]["train"]
                               ["transitions"] for t in config.run.tasks)
    seconds, cpu = clock.rounds(), clock.rounds(clock.cpu)
    sim, avg = server_seconds(config, len(config.run.tasks))
    return {"set": task_set, "clients": len(config.run.tasks), "train_rows": rows, "round_s": seconds,
            "round_cpu_s": cpu, "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "similarity_s": sim,
            "average_s": avg, "epochs": config.representation.local_epochs,
            "batch": config.representation.batch_size, "latent_dim": config.representation.latent_dim}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path("runs/mt50-data/data"))
    parser.add_argument("--sets", default="paper7,mt10,mt50")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--compile", default="on", choices=("on", "off"))
    parser.add_argument("--one", help=argparse.SUPPRESS)  # a child process: one set, JSON on stdout
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one_set(args.one, args.data.absolute(), args.rounds, args.compile)))
        return 0
    results = []
    for name in args.sets.split(","):
        child = subprocess.run([sys.executable, __file__, "--one", name, "--data", str(args.data), "--rounds",
                                str(args.rounds), "--compile", args.compile], capture_output=True, text=True,
                               check=True)
        results.append(json.loads(child.stdout.strip().splitlines()[-1]))
        print(json.dumps(results[-1]), flush=True)
    base = results[0]
    print(f"\nembedded F-DRL, {base['epochs']} local epochs, batch {base['batch']}, ~{base['train_rows']:.0f} train "
          f"rows per client, 1 torch thread, 1 process, compile {args.compile}; rounds timed: {args.rounds}")
    print("CPU: this process's CPU time (one thread: the wall time on an otherwise idle core); the ratio and the "
          "extrapolation use the last round's CPU time")
    print("| set | clients | round 1 wall / CPU (s) | last round wall / CPU (s) | CPU per client (s) | vs first set | "
          "peak RSS (MiB) | eq 9-12 weights (ms) | eq 13 average (ms) | 100 rounds from CPU (min) |\n"
          "|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        cpu = r["round_cpu_s"][-1]
        print(f"| {r['set']} | {r['clients']} | {r['round_s'][0]:.1f} / {r['round_cpu_s'][0]:.1f} | "
              f"{r['round_s'][-1]:.1f} / {cpu:.1f} | {cpu / r['clients']:.2f} | "
              f"{cpu / base['round_cpu_s'][-1]:.2f}x | {r['peak_rss_mib']:.0f} | {1e3 * r['similarity_s']:.3f} | "
              f"{1e3 * r['average_s']:.2f} | {100 * cpu / 60:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
