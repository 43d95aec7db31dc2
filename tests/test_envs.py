"""MetaWorld clients: task names, seeding through gym.make, success-rate evaluation."""

from __future__ import annotations

import numpy as np
import pytest

from fdrl.config import TASKS
from fdrl.envs import ACTION_DIM, OBS_DIM, check_task, evaluate_success, expert_policy, make_env
from fdrl.errors import ConfigError


def test_unknown_task_is_one_line_with_valid_names():
    with pytest.raises(ConfigError) as info:
        check_task("drawer-opne-v3")
    assert "did you mean drawer-open-v3" in str(info.value) and "\n" not in str(info.value)
    assert all(t in str(info.value) for t in TASKS)


def test_spaces_and_seeding():
    first = [make_env("drawer-open-v3", seed=3).reset()[0] for _ in range(2)]
    other = make_env("drawer-open-v3", seed=4).reset()[0]
    assert first[0].shape == (OBS_DIM,)
    np.testing.assert_array_equal(first[0], first[1])
    assert not np.array_equal(first[0], other)
    assert make_env("reach-v3", 0).action_space.shape == (ACTION_DIM,)


def test_evaluate_success_expert_vs_random():
    env = make_env("reach-v3", seed=0, max_episode_steps=150)
    expert_rate, expert_return = evaluate_success(env, expert_policy("reach-v3"), episodes=3, max_steps=150)
    rng = np.random.default_rng(0)
    random_rate, random_return = evaluate_success(env, lambda o: rng.uniform(-1, 1, ACTION_DIM), 3, max_steps=150)
    assert expert_rate == 100.0
    assert random_rate < expert_rate and expert_return > random_return
