"""Collection speed against raw environment stepping, measured side by side in one run.

    python benchmarks/collect_speed.py [--task drawer-open-v3] [--episodes 4] [--repeats 3]

Rows: raw env.step with random actions (the baseline: nothing stored), in-memory collection
(random + noisy expert, `collect_episodes`), and the full `collect_client` (collection + Minari
arrow files + manifest). Prints env-steps/s and the ratio to raw stepping (medians over repeats).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from fdrl.config import CollectSection
from fdrl.data import client_seed, collect_client, collect_episodes
from fdrl.envs import ACTION_DIM, make_env


def raw_steps_per_second(task: str, steps: int) -> float:
    env = make_env(task, seed=client_seed(0, task))
    rng = np.random.default_rng(0)
    env.reset()
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, ACTION_DIM).astype(np.float32))
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--task", default="drawer-open-v3")
    parser.add_argument("--episodes", type=int, default=10, help="random and expert episodes each (default size)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    cfg = CollectSection(random_episodes=args.episodes, expert_episodes=args.episodes)
    steps = 2 * args.episodes * 500
    rows: dict[str, list[float]] = {"raw env.step (random actions)": [], "collect_episodes (in memory)": [],
                                    "collect_client (+ Minari files)": []}
    import minari  # noqa: F401  (a one-time ~1 s import, not part of the per-step cost)

    for _ in range(args.repeats):
        rows["raw env.step (random actions)"].append(raw_steps_per_second(args.task, steps))
        env = make_env(args.task, client_seed(0, args.task))
        start = time.perf_counter()
        collect_episodes(args.task, cfg, seed=0, env=env)
        rows["collect_episodes (in memory)"].append(steps / (time.perf_counter() - start))
        with tempfile.TemporaryDirectory() as tmp:
            env = make_env(args.task, client_seed(0, args.task))
            start = time.perf_counter()
            collect_client(args.task, cfg, 0, Path(tmp) / args.task, env=env)
            rows["collect_client (+ Minari files)"].append(steps / (time.perf_counter() - start))
    base = statistics.median(rows["raw env.step (random actions)"])
    start = time.perf_counter()
    make_env(args.task, 0)
    construction = time.perf_counter() - start
    print(f"task {args.task}, {steps} env steps per row, median of {args.repeats}; all rows exclude MetaWorld's "
          f"environment construction ({construction:.1f} s once per client, the same for any collector)")
    print(f"{'what':36s} {'env-steps/s':>12s} {'vs raw':>8s}")
    for name, values in rows.items():
        median = statistics.median(values)
        print(f"{name:36s} {median:12.0f} {median / base:8.2f}")


if __name__ == "__main__":
    main()
