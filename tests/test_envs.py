"""MetaWorld clients: task names, seeding through gym.make, success-rate evaluation."""

from __future__ import annotations

import numpy as np
import pytest

from fdrl.config import CollectSection
from fdrl.data import collect_episodes
from fdrl.envs import ACTION_DIM, OBS_DIM, TASK_SETS, check_task, make_env
from fdrl.errors import ConfigError


def test_unknown_task_is_one_line_with_the_nearest_valid_name():
    with pytest.raises(ConfigError) as info:
        check_task("drawer-opne-v3")
    assert "did you mean drawer-open-v3" in str(info.value) and "\n" not in str(info.value)
    assert all(name in str(info.value) for name in TASK_SETS)  # names the sets it may choose instead
    assert check_task("push-v3") == "push-v3"  # any v3 task, not only the paper's seven


def test_spaces_and_seeding():
    first = [make_env("drawer-open-v3", seed=3).reset()[0] for _ in range(2)]
    other = make_env("drawer-open-v3", seed=4).reset()[0]
    assert first[0].shape == (OBS_DIM,)
    np.testing.assert_array_equal(first[0], first[1])
    assert not np.array_equal(first[0], other)
    assert make_env("reach-v3", 0).action_space.shape == (ACTION_DIM,)


def test_expert_episodes_succeed_and_random_ones_less():
    """Success at any step (MetaWorld's convention), as collection and evaluation count it."""
    cfg = CollectSection(random_episodes=3, expert_episodes=3, expert_action_noise=0.0)
    episodes = collect_episodes("reach-v3", cfg, seed=0, episode_steps=150)
    rate = [100.0 * np.mean([e.success for e in episodes if e.expert == kind]) for kind in (True, False)]
    mean_return = [np.mean([e.rewards.sum() for e in episodes if e.expert == kind]) for kind in (True, False)]
    assert rate[0] == 100.0
    assert rate[1] < rate[0] and mean_return[0] > mean_return[1]


def _to_handle(obs: np.ndarray, offset=(0.0, 0.0, 0.0), pull: bool = False) -> np.ndarray:
    """P-control of the hand (obs[0:3]) to the drawer handle (obs[4:7]) + ``offset``, gripper open."""
    action = np.zeros(ACTION_DIM, np.float32)
    action[:3] = np.clip(10.0 * (obs[4:7] + np.asarray(offset) - obs[:3]), -1.0, 1.0)
    action[1] = -1.0 if pull else action[1]
    action[3] = -1.0
    return action


def test_drawer_open_reward_pays_reaching_the_handle_without_opening():
    """drawer-open-v3's reward is 5 * (caging + opening) (metaworld, as v2): parking the open gripper in front
    of the handle and pulling from there never opens the drawer, yet earns over half the expert's reward
    per step; approached from above the same pull opens it (docs/experiments/drawer-open-2026-12-15.md)."""
    env = make_env("drawer-open-v3", seed=0, max_episode_steps=150)

    def run(policy):
        obs, _ = env.reset()
        start, rewards, success = obs[4:7].copy(), [], False
        for _ in range(150):
            obs, reward, _, _, info = env.step(policy(obs))
            rewards.append(reward)
            success = success or bool(info["success"])
        return float(np.mean(rewards[-50:])), float(np.abs(obs[5] - start[1])), success

    def front(obs):  # straight at the handle, then full -y within 3 cm
        return _to_handle(obs, pull=bool(np.linalg.norm(obs[:3] - obs[4:7]) < 0.03))

    def above(obs):  # the expert's order: over the handle, down around it, then pull
        if np.linalg.norm(obs[:2] - obs[4:6]) > 0.02:
            return _to_handle(obs, (0.0, 0.0, 0.08))
        return _to_handle(obs, (0.0, 0.0, -0.02), pull=abs(obs[2] - obs[6] + 0.02) <= 0.02)

    hold_reward, hold_moved, hold_success = run(lambda obs: _to_handle(obs))
    front_reward, front_moved, front_success = run(front)
    above_reward, above_moved, above_success = run(above)
    assert hold_moved < 0.01 and front_moved < 0.01 and not hold_success and not front_success
    assert above_moved > 0.15 and above_success
    assert hold_reward > 0.5 * above_reward and hold_reward > 5.0  # caging alone: 5 * (~0.95 + 0.13)
