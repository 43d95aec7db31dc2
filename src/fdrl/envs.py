"""The seven MetaWorld v3 clients: environment factory, seeding, scripted experts, success rate.

MetaWorld 3.1.1 ignores ``reset(seed=...)``; an environment is seeded once through
``gym.make('Meta-World/MT1', env_name=..., seed=...)`` and then draws one of 50 goal variations per
reset. An episode is 500 steps (then truncation); success = ``info['success']`` at any step.
"""

from __future__ import annotations

import difflib
import os
import warnings
from collections.abc import Callable

import numpy as np

from fdrl.config import TASKS
from fdrl.errors import ConfigError

OBS_DIM = 39
"""MetaWorld v3 observation size (the previous frame sits in obs[18:36])."""
ACTION_DIM = 4
"""MetaWorld action size: xyz end-effector delta and gripper, each in [-1, 1]."""
EPISODE_STEPS = 500

os.environ.setdefault("MUJOCO_GL", "egl")
warnings.filterwarnings("ignore", message=".*not within the observation space.*")
warnings.filterwarnings("ignore", message=".*Overriding environment.*")
warnings.filterwarnings("ignore", message=".*Constant\\(s\\) may be too high.*")  # experts' actions; the env clips


def check_task(task: str) -> str:
    """Return ``task`` if it is one of the seven, else a one-line ``ConfigError`` listing them."""
    if task not in TASKS:
        nearest = difflib.get_close_matches(task, TASKS, n=1)
        hint = f" (did you mean {nearest[0]}?)" if nearest else ""
        raise ConfigError(f"unknown task {task!r}{hint}; valid tasks: {', '.join(TASKS)}")
    return task


def make_env(task: str, seed: int, max_episode_steps: int = EPISODE_STEPS):
    """A seeded MetaWorld MT1 environment for ``task`` (gymnasium API)."""
    import gymnasium as gym
    import metaworld  # noqa: F401  (registers the Meta-World/* environments)

    check_task(task)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return gym.make("Meta-World/MT1", env_name=task, seed=int(seed), max_episode_steps=max_episode_steps)


def expert_policy(task: str) -> Callable[[np.ndarray], np.ndarray]:
    """MetaWorld's scripted expert for ``task`` as a function obs -> action."""
    from metaworld.policies import ENV_POLICY_MAP

    policy = ENV_POLICY_MAP[check_task(task)]()

    def act(obs: np.ndarray) -> np.ndarray:
        return np.asarray(policy.get_action(obs), dtype=np.float32)

    return act


def evaluate_success(
    env,
    act: Callable[[np.ndarray], np.ndarray],
    episodes: int,
    max_steps: int = EPISODE_STEPS,
) -> tuple[float, float]:
    """Run ``episodes`` episodes of the deterministic policy ``act``.

    Returns ``(success_rate_percent, mean_return)``; an episode succeeds when ``info['success']``
    is true at any step (MetaWorld convention). The episode runs to truncation even after success.
    """
    successes = 0
    returns = []
    for _ in range(episodes):
        obs, _ = env.reset()
        succeeded, episode_return = False, 0.0
        for _ in range(max_steps):
            obs, reward, terminated, truncated, info = env.step(np.clip(act(obs), -1.0, 1.0))
            episode_return += float(reward)
            succeeded = succeeded or bool(info.get("success", 0.0))
            if terminated or truncated:
                break
        successes += succeeded
        returns.append(episode_return)
    return 100.0 * successes / episodes, float(np.mean(returns))
