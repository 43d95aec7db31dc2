"""Learning check: does our `raw` TD3 learn MetaWorld, and how does it compare with Stable-Baselines3's TD3?

Our four tasks run as ONE batched trainer (one agent per task and reward scale, the same seed index), with
the rl section of the config (defaults, plus ``--set rl.key=value`` overrides); SB3's TD3 runs with
identical hyperparameters (rewards scaled by ``rl.reward_scale`` like ours) on each task in turn, for
``--sb3-steps`` steps (0 = skip). Both evaluate ``rl.eval_episodes`` deterministic episodes every
``rl.eval_every`` steps on an evaluation environment with its own seed; success = ``info['success']`` at any
step. Writes ``<out>/curves.csv`` and prints a table; ``--saturation CHECKPOINT`` prints how many of each
agent's actions sit at the tanh bounds.

    python benchmarks/learning_check.py --steps 50000 --reward-scales 1,0.1 --sb3-steps 20000 --set rl.reward_scale=1
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from fdrl.config import load_config
from fdrl.envs import evaluate_success, make_env
from fdrl.io import write_text
from fdrl.rl.td3 import BatchedTD3
from fdrl.rl.train import AgentSpec, BatchedTrainer, agent_seed

TASKS = ("reach-v3", "drawer-close-v3", "drawer-open-v3", "window-open-v3")


def run_ours(cfg, tasks, seed_index: int, reward_scales: list[float], out: Path, actor_lr: float | None = None,
             critic_lr: float | None = None) -> list[tuple[str, str, list]]:
    """One batched trainer: every task at every reward scale (same seeds), results under ``out/ours``.

    ``actor_lr`` / ``critic_lr`` override ``rl.learning_rate`` for one network's Adam (an experiment: the
    library has one learning rate for both, as Fujimoto et al.'s reference TD3).
    """
    variants = [(t, rs) for rs in reward_scales for t in tasks]
    agents = [AgentSpec("raw", t, seed_index, agent_seed(cfg.run.seed, t, seed_index), out / "ours" / f"rs{rs:g}" / t)
              for t, rs in variants]
    td3 = BatchedTD3([a.seed for a in agents], cfg.rl, None, "cpu")
    td3.actor_optimizer.param_groups[0]["lr"] = actor_lr or cfg.rl.learning_rate
    td3.critic_optimizer.param_groups[0]["lr"] = critic_lr or cfg.rl.learning_rate
    checkpoint = out / "ours" / "checkpoint.safetensors"
    with BatchedTrainer(agents, cfg.rl, td3, cfg.run.episode_steps, checkpoint, cfg.rl.terminate_on_success) as trainer:
        trainer.reward_scale[:] = [rs for _, rs in variants]
        if checkpoint.is_file():
            trainer.load_checkpoint(checkpoint)
        trainer.run()
    return [(f"ours rs={rs:g}", t, rows) for (t, rs), rows in zip(variants, trainer.results, strict=True)]


def run_sb3(cfg, task: str, seed: int, steps: int) -> list[tuple[int, float, float]]:
    from stable_baselines3 import TD3
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.noise import NormalActionNoise

    rl = cfg.rl
    rows: list[tuple[int, float, float]] = []
    eval_env = make_env(task, AgentSpec("raw", task, 0, seed, Path()).eval_seed, cfg.run.episode_steps)  # as ours

    class Evaluate(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % rl.eval_every == 0:
                def act(obs):
                    return self.model.predict(obs, deterministic=True)[0]

                success, mean_return = evaluate_success(eval_env, act, rl.eval_episodes, cfg.run.episode_steps)
                rows.append((self.num_timesteps, success, mean_return))
                print(f"sb3 {task} step {rows[-1][0]} success {rows[-1][1]:g} return {rows[-1][2]:.1f}", flush=True)
            return True

    import gymnasium as gym

    env = make_env(task, AgentSpec("raw", task, 0, seed, Path()).env_seed, cfg.run.episode_steps)
    env = gym.wrappers.TransformReward(env, lambda r: r * rl.reward_scale)  # as our replay buffer stores it
    model = TD3("MlpPolicy", env, learning_rate=rl.learning_rate, buffer_size=min(rl.buffer_size, steps),
                learning_starts=rl.learning_starts, batch_size=rl.batch_size, tau=rl.tau, gamma=rl.gamma,
                train_freq=1, gradient_steps=1, policy_delay=rl.policy_delay, target_policy_noise=rl.target_noise,
                target_noise_clip=rl.target_noise_clip,
                action_noise=NormalActionNoise(np.zeros(4), rl.exploration_noise * np.ones(4)),
                policy_kwargs={"net_arch": list(rl.hidden)}, seed=seed, device="cpu")
    model.learn(total_timesteps=steps, callback=Evaluate())
    return rows


def saturation(checkpoint: Path, hidden: list[int]) -> list[tuple[float, list[float]]]:
    """Per agent of a raw-TD3 checkpoint, on its last 5,000 replay states: the fraction of action components
    with |pi(s)| > 0.99, and the median |pre-tanh activation| of each action dimension (above ~10 the tanh's
    derivative is below 1e-8, Adam's epsilon: that dimension no longer learns)."""
    from fdrl.io import load_tensors
    from fdrl.nn.stacked import StackedMLP

    tensors = load_tensors(checkpoint)
    K = tensors["actor.net.0.weight"].shape[0]
    actor = StackedMLP.seeded([torch.Generator() for _ in range(K)], [39, *hidden, 4], "linear")  # pre-tanh outputs
    actor.load_state_dict({k[len("actor."):]: v for k, v in tensors.items() if k.startswith("actor.")})
    end = int(tensors["buffer.position"].reshape(-1)[0]) if "buffer.position" in tensors else None
    observations = tensors["buffer.observations"][:, :end][:, -5000:]
    with torch.no_grad():
        pre = actor(observations)
    saturated = (pre.tanh().abs() > 0.99).float().mean(dim=(1, 2)).tolist()
    return [(f, pre[k].abs().median(dim=0).values.tolist()) for k, f in enumerate(saturated)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=50_000, help="our TD3's steps per task")
    parser.add_argument("--sb3-steps", type=int, default=0, help="SB3 TD3's steps per task (0 = skip)")
    parser.add_argument("--tasks", default=",".join(TASKS))
    parser.add_argument("--seed-index", type=int, default=0)
    parser.add_argument("--reward-scales", default="", help="comma list: one agent per task and scale, one batch")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--set", action="append", default=[], help="config override, e.g. rl.reward_scale=0.1")
    parser.add_argument("--out", type=Path, default=Path("runs/learning_check"))
    parser.add_argument("--actor-lr", type=float, help="the actor's Adam learning rate (default rl.learning_rate)")
    parser.add_argument("--critic-lr", type=float, help="the critics' Adam learning rate (default rl.learning_rate)")
    parser.add_argument("--saturation", type=Path, help="only print the actor saturation of this checkpoint")
    args = parser.parse_args()
    if args.saturation:
        for k, (fraction, pre) in enumerate(saturation(args.saturation, [256, 256])):
            print(f"agent {k}: |pi(s)| > 0.99 for {fraction:.2f} of action components; median |pre-tanh| per "
                  f"dimension " + " ".join(f"{x:.1f}" for x in pre))
        return
    torch.set_num_threads(args.threads)
    tasks = args.tasks.split(",")
    cfg = load_config(None, [f"rl.total_steps={args.steps or args.sb3_steps}", *args.set])
    curves = []
    start = time.perf_counter()
    if args.steps:
        scales = [float(x) for x in args.reward_scales.split(",")] if args.reward_scales else [cfg.rl.reward_scale]
        for impl, task, rows in run_ours(cfg, tasks, args.seed_index, scales, args.out, args.actor_lr, args.critic_lr):
            curves += [(impl, task, *row) for row in rows]
    ours_s = time.perf_counter() - start
    if args.sb3_steps:
        for task in tasks:
            seed = agent_seed(cfg.run.seed, task, args.seed_index)
            curves += [("sb3", task, *row) for row in run_sb3(cfg, task, seed, args.sb3_steps)]
    write_text(args.out / "curves.csv", "impl,task,step,success,return\n"
               + "".join(f"{i},{t},{s},{su:g},{r:.6g}\n" for i, t, s, su, r in curves))
    print(f"overrides: {args.set or 'none'}; ours {args.steps} steps x {len(tasks)} agents in {ours_s:.0f} s")
    for impl in dict.fromkeys(i for i, *_ in curves):
        for task in tasks:
            rows = [(s, su) for i, t, s, su, _ in curves if i == impl and t == task]
            if rows:
                print(f"{impl:12s} {task:18s} " + " ".join(f"{su:3.0f}" for _, su in rows))


if __name__ == "__main__":
    main()
