"""MetaWorld v3 clients: task names and sets, environment factory, seeding, scripted experts, success rate.

A client is one of MetaWorld's 50 v3 tasks. ``run.tasks`` names tasks or the sets of ``TASK_SETS``:
``paper7`` (the paper's seven, section 4.1), ``mt10`` and ``mt50`` (MetaWorld's own MT10 and MT50 lists,
read from the installed package's ``metaworld.env_dict``); ``resolve_tasks`` expands them.

MetaWorld 3.1.1 ignores ``reset(seed=...)``; an environment is seeded once through
``gym.make('Meta-World/MT1', env_name=..., seed=...)`` and then draws one of 50 goal variations per
reset. An episode is 500 steps (then truncation); success = ``info['success']`` at any step.
"""

from __future__ import annotations

import functools
import os
import warnings
from collections.abc import Callable, Sequence

import numpy as np

from fdrl.errors import ConfigError, did_you_mean

PAPER_TASKS: tuple[str, ...] = (
    "button-press-topdown-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "reach-v3",
    "window-open-v3",
    "window-close-v3",
)
"""The paper's seven MetaWorld v3 tasks (section 4.1), one federated client each: set ``paper7``."""

TASK_SETS: tuple[str, ...] = ("paper7", "mt10", "mt50")
"""Names ``run.tasks`` and ``rl.tasks`` accept for a whole set of tasks (``task_set`` lists one)."""

OBS_DIM = 39
"""MetaWorld v3 observation size (the previous frame sits in obs[18:36])."""
ACTION_DIM = 4
"""MetaWorld action size: xyz end-effector delta and gripper, each in [-1, 1]."""
EPISODE_STEPS = 500

os.environ.setdefault("MUJOCO_GL", "egl")
warnings.filterwarnings("ignore", message=".*not within the observation space.*")
warnings.filterwarnings("ignore", message=".*Overriding environment.*")
warnings.filterwarnings("ignore", message=".*Constant\\(s\\) may be too high.*")  # experts' actions; the env clips


@functools.cache
def _benchmark_lists() -> dict[str, tuple[str, ...]]:
    """MetaWorld's MT10 and MT50 task lists, in the installed package's order (importing it loads MuJoCo)."""
    from metaworld.env_dict import MT10_V3, MT50_V3

    return {"mt10": tuple(MT10_V3), "mt50": tuple(MT50_V3)}


def task_set(name: str) -> tuple[str, ...]:
    """The tasks of set ``name`` (one of ``TASK_SETS``), in the benchmark's order."""
    if name == "paper7":
        return PAPER_TASKS
    if name not in TASK_SETS:
        raise ConfigError(f"unknown task set {name!r}; valid sets: {', '.join(TASK_SETS)}")
    return _benchmark_lists()[name]


def all_tasks() -> tuple[str, ...]:
    """Every MetaWorld v3 task name (MT50)."""
    return task_set("mt50")


def check_task(task: str, key: str = "") -> str:
    """Return ``task`` if it is a MetaWorld v3 task, else a one-line ``ConfigError`` (naming the config ``key``
    when given) with the nearest valid name."""
    if task in PAPER_TASKS or task in all_tasks():  # the paper's seven are checked without importing MetaWorld
        return task
    hint = did_you_mean(task, [*all_tasks(), *TASK_SETS], cutoff=0.5)
    where = f"{key}: " if key else ""
    raise ConfigError(f"{where}unknown task {task!r}{hint}; use a MetaWorld v3 task name (e.g. {PAPER_TASKS[0]}) "
                      f"or a set: {', '.join(TASK_SETS)}")


def resolve_tasks(names: Sequence[str], key: str = "run.tasks") -> list[str]:
    """Expand set names (``TASK_SETS``) in ``names`` into their tasks, in order, and check every task name.

    ``["mt10"]`` is MT10's ten tasks; ``["paper7", "push-v3"]`` the seven and push. A task listed twice (also
    through two sets that share it) is a one-line ``ConfigError`` naming ``key``, as is an unknown name."""
    tasks: list[str] = []
    for name in names:
        for task in task_set(name) if name in TASK_SETS else (check_task(name, key),):
            if task in tasks:
                raise ConfigError(f"{key} lists {task!r} twice (also through a set: {', '.join(TASK_SETS)}); "
                                  f"list each task once")
            tasks.append(task)
    return tasks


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
