"""TD3 throughput on this machine: SB3 TD3 (one process, two side by side) vs our single and batched agents.

Every configuration runs the full training loop (environment steps + one TD3 update per step) with the
same hyperparameters (2x256 networks, batch 256, policy delay 2) on MetaWorld tasks, after a warm-up
that fills the buffer. Configurations are interleaved and repeated; the table gives medians and the
ratios to one SB3 process measured in the same run.

    python benchmarks/td3_throughput.py                    # a few minutes
    python benchmarks/td3_throughput.py --agents 1,3,6,21 --steps 300 --repeats 3 --precision fp32,bf16
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import time
from pathlib import Path

import numpy as np
import torch

TASKS = ("reach-v3", "drawer-close-v3", "drawer-open-v3", "window-open-v3", "door-open-v3",
         "button-press-topdown-v3", "window-close-v3")
WARMUP = 300


def _sb3_model(seed: int):
    from stable_baselines3 import TD3
    from stable_baselines3.common.noise import NormalActionNoise

    from fdrl.envs import make_env

    model = TD3("MlpPolicy", make_env(TASKS[seed % len(TASKS)], seed), learning_rate=3e-4, buffer_size=100_000,
                learning_starts=WARMUP, batch_size=256, tau=0.005, gamma=0.99, train_freq=1, gradient_steps=1,
                policy_delay=2, target_policy_noise=0.2, target_noise_clip=0.5,
                action_noise=NormalActionNoise(np.zeros(4), 0.2 * np.ones(4)), policy_kwargs={"net_arch": [256, 256]},
                seed=seed, device="cpu")
    model.learn(total_timesteps=WARMUP + 20)
    return model


def _time_sb3(model, steps: int) -> float:
    start = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def _sb3_worker(args: tuple[int, int, int]) -> float:
    steps, threads, seed = args
    torch.set_num_threads(threads)
    return _time_sb3(_sb3_model(seed), steps)


def sb3_parallel(processes: int, steps: int, threads: int) -> float:
    """Aggregate agent-steps per second of ``processes`` SB3 runs side by side (each timed after its warm-up)."""
    with mp.get_context("spawn").Pool(processes) as pool:
        return sum(pool.map(_sb3_worker, [(steps, threads, seed) for seed in range(processes)]))


def our_trainer(agents: int, precision: str, adam: str):
    """Our batched trainer with ``agents`` agents on the tasks in turn, its buffer warmed up."""
    from fdrl.config import load_config
    from fdrl.rl.td3 import BatchedTD3
    from fdrl.rl.train import AgentSpec, BatchedTrainer

    cfg = load_config(None, ["rl.total_steps=100000", f"rl.learning_starts={WARMUP}", f"rl.precision={precision}"])
    specs = [AgentSpec("raw", TASKS[k % len(TASKS)], 0, k, Path("/nonexistent")) for k in range(agents)]
    td3 = BatchedTD3([a.seed for a in specs], cfg.rl, None, "cpu")
    if adam != "fused":
        td3.actor_optimizer = torch.optim.Adam(td3.actor.parameters(), lr=cfg.rl.learning_rate, foreach=True)
        td3.critic_optimizer = torch.optim.Adam(td3.critic.parameters(), lr=cfg.rl.learning_rate, foreach=True)
    trainer = BatchedTrainer(specs, cfg.rl, td3, 500, None)
    for _ in range(WARMUP + 20):
        trainer.env_step()
        if trainer.step > WARMUP:
            trainer.train_step()
    return trainer


def time_ours(trainer, steps: int) -> tuple[float, float]:
    """(agent-steps per second, ms per update per agent) over ``steps`` steps of the full loop."""
    update_s, start = 0.0, time.perf_counter()
    for _ in range(steps):
        trainer.env_step()
        t = time.perf_counter()
        trainer.train_step()
        update_s += time.perf_counter() - t
    total = time.perf_counter() - start
    agents = len(trainer.agents)
    return agents * steps / total, 1e3 * update_s / (steps * agents)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", default="1,3,6,21", help="batch sizes K of our trainer")
    parser.add_argument("--steps", type=int, default=200, help="timed steps per measurement")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--precision", default="fp32", help="comma list of fp32, bf16")
    parser.add_argument("--adam", default="fused", help="comma list of fused, foreach")
    parser.add_argument("--no-sb3", action="store_true")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    configs: list[tuple[str, object]] = []
    if not args.no_sb3:
        sb3 = _sb3_model(0)
        configs += [("SB3 TD3, 1 process", lambda: (_time_sb3(sb3, args.steps), float("nan"))),
                    ("SB3 TD3, 2 processes", lambda: (sb3_parallel(2, args.steps, max(1, args.threads // 2)),
                                                      float("nan")))]
    for adam in args.adam.split(","):
        for k in (int(x) for x in args.agents.split(",")):
            trainer = our_trainer(k, "fp32", adam)
            for precision in args.precision.split(","):  # one trainer per K; the precision is switched per window
                def window(t=trainer, p=precision):
                    t.td3.cfg.precision = p
                    return time_ours(t, args.steps)
                configs.append((f"ours K={k} {precision} adam={adam}", window))
    samples: dict[str, list[tuple[float, float]]] = {name: [] for name, _ in configs}
    for _ in range(args.repeats):  # interleaved, so load changes on the shared machine hit every row alike
        for name, fn in configs:
            samples[name].append(fn())
    base = statistics.median(s for s, _ in samples[configs[0][0]]) if not args.no_sb3 else float("nan")
    print(f"threads={args.threads}, {args.steps} timed steps, median of {args.repeats} (min-max)")
    print(f"{'configuration':34s} {'agent-steps/s':>22s} {'ms/update/agent':>16s} {'x SB3 (1 proc)':>15s}")
    for name, _ in configs:
        rates = [s for s, _ in samples[name]]
        ms = statistics.median(m for _, m in samples[name])
        rate = statistics.median(rates)
        print(f"{name:34s} {rate:8.1f} ({min(rates):5.1f}-{max(rates):5.1f}) {ms:16.2f} {rate / base:15.2f}")


if __name__ == "__main__":
    main()
