"""Environment stepping speed (``fdrl.rl.vecenv``): this tree's ``AgentEnvs`` against an older commit's vecenv.py.

For every K (agents) and W (``rl.env_workers``; 1 = in this process) both implementations step the same MetaWorld
environments with the same random actions, resetting finished episodes as the trainer does (step, then reset the
ended ones). Every configuration is built once, then the timed stretches are interleaved over ``--repeats``
rounds, old first in even rounds and new first in odd ones (ABBA). The table gives the median agent-steps/s and the
CPU time per agent-step (this process and its workers: on a loaded machine the steadier measure), each with new/old
(wall: new's rate over old's; CPU: new's time over old's). Each round also checks that old and new returned
the same observations, bit for bit.

    python benchmarks/env_step_speed.py                          # K = 5, 21; W = 1, 2; against 8f9b16d
    python benchmarks/env_step_speed.py --agents 21 --workers 1,4 --steps 500 --repeats 5 --old <commit>

The old implementation is ``git show <commit>:src/fdrl/rl/vecenv.py``, imported from a temporary module (its
``make_envs``); its worker processes import it from there too.
"""

from __future__ import annotations

import argparse
import importlib
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from fdrl.envs import ACTION_DIM, PAPER_TASKS
from fdrl.rl.vecenv import AgentEnvs

ROOT = Path(__file__).resolve().parents[1]


def old_module(commit: str, directory: Path):
    """The vecenv.py of ``commit`` as module ``vecenv_<commit>`` (importable by spawned workers: sys.path)."""
    name = f"vecenv_{commit}"
    source = subprocess.run(["git", "show", f"{commit}:src/fdrl/rl/vecenv.py"], cwd=ROOT, check=True,
                            capture_output=True, text=True).stdout
    (directory / f"{name}.py").write_text(source)
    sys.path.insert(0, str(directory))
    return importlib.import_module(name)


def specs(K: int) -> dict[str, list[tuple[str, int]]]:
    tasks = [PAPER_TASKS[k % len(PAPER_TASKS)] for k in range(K)]
    return {"train": [(t, 100 + k) for k, t in enumerate(tasks)], "eval": [(t, 200 + k) for k, t in enumerate(tasks)]}


class Stepper:
    """One implementation's environments of K agents, stepped like the trainer steps them."""

    def __init__(self, envs, K: int, episode_steps: int) -> None:
        self.envs, self.K, self.episode_steps = envs, K, episode_steps
        self.obs = envs.reset("train", np.arange(K))
        self.rng = np.random.default_rng(0)

    def cpu(self) -> float:
        """CPU seconds used so far by this process and this implementation's worker processes."""
        ticks = 0
        for pid in self.envs.pids:
            ticks += sum(int(x) for x in Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[11:13])
        return time.process_time() + ticks / os.sysconf("SC_CLK_TCK")

    def run(self, steps: int) -> tuple[float, float]:
        """Wall and CPU seconds for ``steps`` steps of every agent (with the resets of the episodes that end)."""
        started, cpu = time.perf_counter(), self.cpu()
        for _ in range(steps):
            actions = self.rng.uniform(-1.0, 1.0, (self.K, ACTION_DIM)).astype(np.float32)
            self.envs.step_async("train", actions)
            step = self.envs.step_wait()
            self.obs = step.obs
            ended = np.flatnonzero(step.terminated | step.truncated)
            if len(ended):
                self.obs[ended] = self.envs.reset("train", ended)
        return time.perf_counter() - started, self.cpu() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", default="5,21", help="comma list of K")
    parser.add_argument("--workers", default="1,2", help="comma list of rl.env_workers (1 = in process)")
    parser.add_argument("--steps", type=int, default=200, help="timed steps per configuration and round")
    parser.add_argument("--episode-steps", type=int, default=100, help="episode length (resets inside the timing)")
    parser.add_argument("--repeats", type=int, default=4, help="rounds (even: as many old-first as new-first)")
    parser.add_argument("--old", default="8f9b16d", help="commit whose vecenv.py is the baseline")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as directory:
        old = old_module(args.old, Path(directory))
        makers = {f"old {args.old}": lambda s, w: old.make_envs(s, args.episode_steps, w),
                  "new": lambda s, w: AgentEnvs(s, args.episode_steps, w)}
        configs = [(K, W) for K in map(int, args.agents.split(",")) for W in map(int, args.workers.split(","))]
        steppers = {(K, W, name): Stepper(make(specs(K), W), K, args.episode_steps)
                    for K, W in configs for name, make in makers.items()}
        seconds: dict[tuple, list[float]] = {key: [] for key in steppers}
        try:
            for round_ in range(args.repeats):
                for K, W in configs:
                    for name in list(makers)[::1 if round_ % 2 == 0 else -1]:
                        seconds[K, W, name].append(steppers[K, W, name].run(args.steps))
                    same = len({steppers[K, W, name].obs.tobytes() for name in makers}) == 1
                    if not same:
                        raise SystemExit(f"K={K} W={W}: old and new observations differ")
        finally:
            for stepper in steppers.values():
                stepper.envs.close()

    print(f"env steps, {args.steps} steps x {args.repeats} rounds, episodes of {args.episode_steps}; old = {args.old}; "
          f"observations identical old vs new in every round. new/old: geometric mean of the rounds' ratios; "
          f"CPU: this process and the workers")
    print(f"{'K':>3} {'W':>2} | {'agent-steps/s old':>17} {'new':>6} {'new/old':>7} | {'CPU us/agent-step old':>21} "
          f"{'new':>6} {'new/old':>7} | rounds' wall new/old")
    for K, W in configs:
        wall, cpu = ({name: np.array([K * args.steps / r[i] for r in seconds[K, W, name]]) for name in makers}
                     for i in (0, 1))
        (old_rate, new_rate), (old_cpu, new_cpu) = ([np.median(v) for v in d.values()] for d in (wall, cpu))
        wall_ratio, cpu_ratio = (np.exp(np.mean(np.log(n / o))) for o, n in (wall.values(), cpu.values()))
        rounds = " ".join(f"{n / o:.2f}" for o, n in zip(*wall.values(), strict=True))
        print(f"{K:>3} {W:>2} | {old_rate:>17.0f} {new_rate:>6.0f} {wall_ratio:>7.3f} | {1e6 / old_cpu:>21.0f} "
              f"{1e6 / new_cpu:>6.0f} {1 / cpu_ratio:>7.3f} | {rounds}")

if __name__ == "__main__":
    main()
