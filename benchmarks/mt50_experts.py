"""Collect every MT50 task at the default (paper) size and record each scripted expert's measured success rate.

    nice python benchmarks/mt50_experts.py --out runs/mt50-data [--set mt50] [--clean-episodes 5] \\
        [--doc docs/experiments/mt50-experts-<date>.md]

Per task of the set: ``fdrl collect``'s own code (``fdrl.pipeline.collect`` into ``<out>``, a run directory whose
datasets ``benchmarks/pretrain_speed.py --clients`` reuses), then the expert's success rate in the collected noisy
expert episodes (``collect.expert_action_noise``, the manifest's ``success_rate.expert``), whether ``fdrl collect``
warned (``fdrl.data.expert_warning``), and the noiseless expert's success over ``--clean-episodes`` fresh
episodes (``fdrl.envs.evaluate_success``, a separately seeded environment): is a miss the expert's or the noise's?
Prints a Markdown table (and writes it to ``--doc`` with a header naming the settings).
"""

from __future__ import annotations

import argparse
import platform
import time
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path

from fdrl.config import load_config
from fdrl.data import client_seed
from fdrl.envs import evaluate_success, expert_policy, make_env
from fdrl.io import read_json
from fdrl.pipeline import collect, prepare_run_dir
from fdrl.progress import RecordingProgress


def clean_success(task: str, episodes: int, seed: int) -> float:
    """The noiseless expert's success (%) on ``episodes`` episodes of an environment seeded apart from collection's."""
    env = make_env(task, client_seed(seed, task) + 7)
    try:
        return evaluate_success(env, expert_policy(task), episodes)[0]
    finally:
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("runs/mt50-data"))
    parser.add_argument("--set", default="mt50", help="task set (paper7, mt10, mt50)")
    parser.add_argument("--clean-episodes", type=int, default=5)
    parser.add_argument("--doc", type=Path)
    parser.add_argument("--set-key", action="append", default=[], help="extra key=value config overrides")
    args = parser.parse_args()
    config = load_config(None, [f"run.tasks={args.set}", *args.set_key])
    layout = prepare_run_dir(config, args.out)
    rows = []
    started = time.perf_counter()
    for task in config.run.tasks:
        recorder = RecordingProgress()
        start = time.perf_counter()
        collect(config, layout, recorder, [task])
        seconds = time.perf_counter() - start
        manifest = read_json(layout.dataset(task) / "manifest.json")
        clean = clean_success(task, args.clean_episodes, config.run.seed) if args.clean_episodes else float("nan")
        rows.append((task, manifest["success_rate"]["expert"], manifest["success_rate"]["random"], clean,
                     bool(manifest.get("expert_warning")), sum(s["transitions"] for s in manifest["splits"].values()),
                     seconds))
        print(f"{task}: noisy expert {rows[-1][1]:.0f}%, clean {clean:.0f}%, {seconds:.1f} s", flush=True)
    total = time.perf_counter() - started
    lines = ["| task | noisy expert success (%) | random success (%) | noiseless expert success (%) | "
             "`fdrl collect` warned | transitions | collect (s) |", "|---|---|---|---|---|---|---|"]
    for task, noisy, random, clean, warned, transitions, seconds in rows:
        lines.append(f"| {task} | {noisy:.0f} | {random:.0f} | {clean:.0f} | {'yes' if warned else 'no'} | "
                     f"{transitions} | {seconds:.1f} |")
    table = "\n".join(lines)
    print(table)
    c = config.collect
    below = [r[0] for r in rows if r[4]]
    never = [r[0] for r in rows if r[1] == 0]
    summary = (f"{len(rows)} tasks, {c.random_episodes} random + {c.expert_episodes} noisy expert episodes each "
               f"(collect.expert_action_noise = {c.expert_action_noise}), {config.run.episode_steps} steps, "
               f"run.seed = {config.run.seed}; noiseless expert: {args.clean_episodes} episodes per task. "
               f"Collection + noiseless check took {total / 60:.1f} min on {platform.processor() or platform.machine()}"
               f" (nice, shared 2-core box). Expert below 100% in the collected episodes (`fdrl collect` warns): "
               f"{len(below)} of {len(rows)} ({', '.join(below) or 'none'}); never succeeded: "
               f"{', '.join(never) or 'none'}.")
    print(summary)
    if args.doc:
        date = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
        versions = ", ".join(f"{p} {metadata.version(p)}" for p in ("metaworld", "mujoco", "gymnasium"))
        args.doc.write_text(f"# Scripted experts of {args.set} ({date})\n\nMeasured with "
                            f"`nice python benchmarks/mt50_experts.py --set {args.set} --clean-episodes "
                            f"{args.clean_episodes}` ({versions}).\n\n{summary}\n\n{table}\n")


if __name__ == "__main__":
    main()
