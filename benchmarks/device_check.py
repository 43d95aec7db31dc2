"""The measurements of ``benchmarks/device_check.sh``, one subcommand per section; each appends its numbers to a
JSON-lines file (``--results``) and prints them; ``predict`` turns them into the paper protocol's predicted time.

    python benchmarks/device_check.py info
    python benchmarks/device_check.py throughput --device cuda --agents 21,105 --env-workers 1,15
    python benchmarks/device_check.py graphs --device cuda --agents 21,105 --paths today,device-sampling,cudagraph
    python benchmarks/device_check.py pretrain --device cuda --rounds 2
    python benchmarks/device_check.py slice --device cuda --agents 105 --steps 6000 --eval-every 3000
    python benchmarks/device_check.py predict

``--tiny`` (the dry run) shrinks every section to seconds on a CPU: smoke-sized pretraining, 2x32 networks,
50-step episodes; its numbers only show that the section runs. The cost model is docs/scaling.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

TASKS = ("reach-v3", "drawer-close-v3", "drawer-open-v3", "window-open-v3", "door-open-v3",
         "button-press-topdown-v3", "window-close-v3")
PAPER = {"methods": 5, "pretrained_methods": 3, "tasks": 7, "seeds": 3, "steps": 200_000, "learning_starts": 5_000,
         "eval_every": 5_000, "eval_episodes": 10, "episode_steps": 500, "rounds": 100}
"""The protocol (configs/paper.toml, defaults where it states none) that ``predict`` extrapolates to."""
TINY_RL = ["rl.hidden=32,32", "rl.batch_size=32"]


def record(path: Path, section: str, values: dict) -> None:
    values = {"section": section, **values}
    with open(path, "a") as fh:
        fh.write(json.dumps(values) + "\n")
    print(json.dumps(values), flush=True)


def read(path: Path) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            row = json.loads(line)
            out.setdefault(row["section"], []).append(row)
    return out


def info(args) -> None:
    commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip() or "unknown (no git)"
    dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()
    cuda = torch.cuda.is_available()
    import gymnasium
    import metaworld  # noqa: F401
    import mujoco

    from fdrl.workers import usable_cores
    record(args.results, "info", {
        "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"), "commit": commit + (" (+ local changes)" if dirty
                                                                                     else ""),
        "host": platform.node(), "cpu": platform.processor() or platform.machine(), "usable_cores": usable_cores(),
        "load_average": round(os.getloadavg()[0], 2), "python": platform.python_version(), "torch": torch.__version__,
        "cuda": torch.version.cuda if cuda else None, "gpu": torch.cuda.get_device_name(0) if cuda else None,
        "mujoco": mujoco.__version__, "gymnasium": gymnasium.__version__})


def throughput(args) -> None:
    """Agent-steps/s of the full loop (env step + one update per step) per (K, W), interleaved, paper sizes."""
    import td3_throughput as bench

    if args.tiny:
        bench.SIZES["tiny"] = (TINY_RL, 50)
    size = "tiny" if args.tiny else "paper"
    bench.WARMUP = args.warmup
    runs = []
    for k in (int(x) for x in args.agents.split(",")):
        for w in (int(x) for x in args.env_workers.split(",")):
            if w <= 1 and k > args.in_process_max:
                continue  # making 100+ environments one after another costs minutes; the workers make them at once
            start = time.perf_counter()
            trainer = bench.our_trainer(k, args.precision, w, size, args.device)
            runs.append((k, trainer.envs.workers, trainer, time.perf_counter() - start, []))
    try:
        for _ in range(args.repeats):
            for _k, _w, trainer, _, samples in runs:
                samples.append(bench.time_ours(trainer, args.steps))
    finally:
        for run in runs:
            run[2].close()
    for k, w, _, made_s, samples in runs:
        record(args.results, "throughput", {
            "device": args.device, "precision": args.precision, "agents": k, "env_workers": w,
            "agent_steps_per_s": round(statistics.median(s.rate for s in samples), 1),
            "env_ms_per_step": round(statistics.median(s.env_wall_ms for s in samples), 3),
            "update_ms_per_step": round(statistics.median(s.update_wall_ms for s in samples), 3),
            "setup_and_warmup_s": round(made_s, 1), "steps": args.steps, "repeats": args.repeats})


def graphs(args) -> None:
    """The TD3 update alone (no environments) at paper sizes per K and path: today's eager update with host draws,
    the eager update with device draws, CUDA graphs and torch.compile (``rl.update_graph``; compile only for K in
    ``--compile-agents``: each shape compiles for ~1 min). One record per (K, path), written as soon as it is timed,
    so a section cut short keeps what it measured."""
    import td3_throughput as bench

    if args.tiny:
        bench.SIZES["tiny"] = (TINY_RL, 50)
    size = "tiny" if args.tiny else "paper"
    compile_agents = {int(x) for x in args.compile_agents.split(",") if x}
    for k in (int(x) for x in args.agents.split(",")):
        paths = args.paths.split(",")
        # the quick paths interleaved, then compile on its own (a compile cut short by the section's limit loses
        # only its own row)
        for group in ([p for p in paths if p != "compile"], ["compile"] if "compile" in paths and k in compile_agents
                      else []):
            for row in bench.updates_only([k], group, args.device, args.precision, size, args.steps, args.repeats):
                record(args.results, "graphs", {"device": args.device, "precision": args.precision, "size": size,
                                                **row})


def pretrain(args) -> None:
    """Wall seconds per federated round of the embedded runner (fdrl, every pretraining seed batched) on ``device``,
    at the paper's sizes (collection included once, timed separately)."""
    from fdrl.config import load_config
    from fdrl.federation.inprocess import run_embedded
    from fdrl.pipeline import collect, prepare_run_dir
    from fdrl.progress import NullProgress

    class Clock(NullProgress):
        """The wall time at each completed round."""

        def start(self, name: str, total: int | None) -> None:
            self.stamps = [time.perf_counter()]

        def advance(self, name: str, n: int = 1) -> None:
            if n:
                self.stamps.append(time.perf_counter())

    preset, overrides = ("smoke", []) if args.tiny else ("paper", [])
    config = load_config(preset, [*overrides, f"federation.rounds={args.rounds}", f"run.device={args.device}"])
    layout = prepare_run_dir(config, args.work / "pretrain")
    start = time.perf_counter()
    collect(config, layout)
    collect_s = time.perf_counter() - start
    clock = Clock()
    start = time.perf_counter()
    run_embedded(config, layout, "fdrl", args.device, clock)
    total = time.perf_counter() - start
    rounds = [b - a for a, b in zip(clock.stamps, clock.stamps[1:], strict=False)]
    record(args.results, "pretrain", {
        "device": args.device, "preset": preset, "rounds": len(rounds),
        "local_epochs": config.representation.local_epochs, "clients": len(config.run.tasks),
        "seeds_batched": config.rl.seeds if config.federation.pretrain_per_seed else 1,
        "first_round_s": round(rounds[0], 2), "round_s": round(statistics.median(rounds[1:] or rounds), 2),
        "stage_s": round(total, 1), "collect_s": round(collect_s, 1),
        "collect_env_steps": len(config.run.tasks) * (config.collect.random_episodes + config.collect.expert_episodes)
        * config.run.episode_steps})


def slice_(args) -> None:
    """A timed slice of the protocol: ``agents`` raw TD3 agents (the 7 tasks in turn) at the paper's sizes, a short
    warm-up, then ``steps`` steps with an update each and an evaluation (paper's episodes) every ``eval_every``."""
    from fdrl.config import load_config
    from fdrl.rl.td3 import BatchedTD3
    from fdrl.rl.train import AgentSpec, BatchedTrainer

    episode = 50 if args.tiny else PAPER["episode_steps"]
    total = args.warmup + args.steps
    cfg = load_config(None, [*(TINY_RL if args.tiny else []), f"rl.total_steps={total}",
                             f"rl.learning_starts={args.warmup}", f"rl.eval_every={args.eval_every}",
                             f"rl.eval_episodes={args.eval_episodes or (2 if args.tiny else PAPER['eval_episodes'])}",
                             f"rl.env_workers={args.env_workers}", f"rl.precision={args.precision}",
                             f"rl.update_graph={args.update_graph}", f"rl.overlap_env_update={args.overlap}",
                             f"rl.device_sampling={str(args.update_graph != 'off').lower()}"])
    agents = [AgentSpec("raw", TASKS[k % len(TASKS)], k // len(TASKS), 1000 + k, args.work / "slice" / str(k))
              for k in range(args.agents)]
    made = time.perf_counter()
    td3 = BatchedTD3([a.seed for a in agents], cfg.rl, None, args.device)
    trainer = BatchedTrainer(agents, cfg.rl, td3, episode, None)
    trainer.envs.open("eval")  # else the first evaluation would include making them
    made = time.perf_counter() - made
    phases = {"warmup": 0.0, "train": 0.0, "eval": 0.0}
    cpu = dict.fromkeys(phases, 0.0)  # this process's CPU seconds (in-process stepping: the whole cost)
    evaluations = 0
    sync = torch.cuda.synchronize if str(args.device).startswith("cuda") else (lambda: None)
    start = time.perf_counter()
    try:
        while trainer.step < total:
            t, c = time.perf_counter(), time.process_time()
            trainer.step_and_update(total)  # (rl.overlap_env_update: the next env step may start before this update)
            sync()
            phase = "warmup" if trainer.step <= cfg.rl.learning_starts else "train"
            phases[phase] += time.perf_counter() - t
            cpu[phase] += time.process_time() - c
            if trainer.step % cfg.rl.eval_every == 0:
                t, c = time.perf_counter(), time.process_time()
                trainer.record_evaluation()
                phases["eval"] += time.perf_counter() - t
                cpu["eval"] += time.process_time() - c
                evaluations += 1
    finally:
        trainer.close()
    wall = time.perf_counter() - start
    record(args.results, "slice", {
        "device": args.device, "precision": args.precision, "agents": args.agents, "env_workers": trainer.envs.workers,
        "update_graph": args.update_graph, "overlap_env_update": args.overlap,
        "overlapped_steps": trainer.overlapped_steps, "threads": torch.get_num_threads(),
        "warmup_steps": args.warmup, "train_steps": args.steps, "evaluations": evaluations,
        "eval_episodes": cfg.rl.eval_episodes, "episode_steps": episode, "setup_s": round(made, 1),
        "wall_s": round(wall, 1), "warmup_ms_per_step": round(1e3 * phases["warmup"] / max(args.warmup, 1), 3),
        "train_ms_per_step": round(1e3 * phases["train"] / max(args.steps, 1), 3),
        "eval_s_each": round(phases["eval"] / max(evaluations, 1), 2),
        "cpu_warmup_ms_per_step": round(1e3 * cpu["warmup"] / max(args.warmup, 1), 3),
        "cpu_train_ms_per_step": round(1e3 * cpu["train"] / max(args.steps, 1), 3),
        "cpu_eval_s_each": round(cpu["eval"] / max(evaluations, 1), 2), "load_average": round(os.getloadavg()[0], 2),
        "mean_success_last_eval": round(float(np.mean([rows[-1][1] for rows in trainer.results if rows])), 1)
        if evaluations else None})


def predict(args) -> None:
    """The paper protocol's predicted wall time from the measured sections (the model of docs/scaling.md)."""
    rows = read(args.results)
    p = PAPER
    agents = p["methods"] * p["tasks"] * p["seeds"]
    evaluations = p["steps"] // p["eval_every"]
    pre = rows.get("pretrain", [{}])[-1]
    pretrain_s = p["pretrained_methods"] * p["rounds"] * pre.get("round_s", float("nan"))
    collect_s = pre.get("collect_s", float("nan"))
    if pre.get("preset") != "paper":
        collect_s = pretrain_s = float("nan")  # a dry run's smoke-sized rounds say nothing about the paper's
    hours = lambda seconds: round(seconds / 3600, 2)  # noqa: E731
    for s in rows.get("slice", []):
        # the protocol's 105 agents as batches of the slice's size (K = 105: one batch)
        scale = s["episode_steps"] * s["eval_episodes"] / (p["episode_steps"] * p["eval_episodes"])
        eval_s = s["eval_s_each"] / scale
        train_s = agents / s["agents"] * (p["learning_starts"] * s["warmup_ms_per_step"] / 1e3
                                          + (p["steps"] - p["learning_starts"]) * s["train_ms_per_step"] / 1e3
                                          + evaluations * eval_s)
        record(args.results, "predict", {
            "from": f"slice K={s['agents']} W={s['env_workers']} {s['device']} update {s.get('update_graph', 'off')}",
            "batches": agents / s["agents"],
            "collect_h": hours(collect_s), "pretrain_h": hours(pretrain_s), "train_h": hours(train_s),
            "protocol_h": hours(collect_s + pretrain_s + train_s)})
        for t in rows.get("throughput", []):
            # K-agent batches (K = 21: one trainer per method, as `fdrl run` trains them): every step at the measured
            # rate (warm-up too: an upper bound), evaluation scaled per agent from the slice (env-bound)
            step_s = t["agents"] / t["agent_steps_per_s"]
            train_s = agents / t["agents"] * (p["steps"] * step_s + evaluations * eval_s * t["agents"] / s["agents"])
            record(args.results, "predict", {
                "from": f"throughput K={t['agents']} W={t['env_workers']} {t['device']} + slice evaluation",
                "batches": agents / t["agents"], "collect_h": hours(collect_s), "pretrain_h": hours(pretrain_s),
                "train_h": hours(train_s), "protocol_h": hours(collect_s + pretrain_s + train_s)})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("section", choices=("info", "throughput", "graphs", "pretrain", "slice", "predict"))
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--results", type=Path, default=Path("runs/device-check/results.jsonl"))
    parser.add_argument("--work", type=Path, default=Path("runs/device-check"))
    parser.add_argument("--tiny", action="store_true", help="dry-run sizes (seconds on a CPU)")
    parser.add_argument("--agents", default="21,105")
    parser.add_argument("--env-workers", default="1,0", help="throughput: comma list; slice: one value (0 = auto)")
    parser.add_argument("--in-process-max", type=int, default=21, help="throughput: largest K stepped in-process")
    parser.add_argument("--precision", default="fp32")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--warmup", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--eval-every", type=int, default=3000)
    parser.add_argument("--eval-episodes", type=int, default=0, help="slice: 0 = the paper's 10 (2 with --tiny)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--paths", default="today,device-sampling,cudagraph,compile",
                        help="graphs: comma list of the update's paths (benchmarks/td3_throughput.py UPDATE_PATHS)")
    parser.add_argument("--compile-agents", default="105", help="graphs: the K that compile (each ~1 min)")
    parser.add_argument("--update-graph", default="off", help="slice: rl.update_graph (not off: device draws too)")
    parser.add_argument("--overlap", default="true", choices=["true", "false"],
                        help="slice: rl.overlap_env_update (the next env step during critic-only updates)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    args.results.parent.mkdir(parents=True, exist_ok=True)
    args.work.mkdir(parents=True, exist_ok=True)
    if args.section == "slice":
        args.agents, args.env_workers = int(args.agents.split(",")[-1]), int(args.env_workers.split(",")[-1])
    {"info": info, "throughput": throughput, "graphs": graphs, "pretrain": pretrain, "slice": slice_,
     "predict": predict}[args.section](args)


if __name__ == "__main__":
    main()
