"""Offline datasets: Minari files, shapes and dtypes, determinism, disjoint splits, expert vs random."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fdrl.config import CollectSection
from fdrl.data import collect_episodes, episodes_to_transitions, load_client_data, split_episodes
from fdrl.envs import ACTION_DIM, OBS_DIM
from fdrl.errors import DataError


def test_minari_datasets_load_with_shapes_and_dtypes(small_datasets):
    layout, manifests = small_datasets
    for task, manifest in manifests.items():
        data = load_client_data(layout.dataset(task), task)
        for split in (data.train, data.validation):
            assert split.observations.shape == (len(split), OBS_DIM) and split.observations.dtype == np.float32
            assert split.next_observations.shape == (len(split), OBS_DIM)
            assert split.actions.shape == (len(split), ACTION_DIM) and split.actions.dtype == np.float32
            assert split.rewards.shape == (len(split),) and split.terminations.dtype == bool
            assert np.abs(split.actions).max() <= 1.0
            # consecutive rows of one episode chain: s'_t == s_{t+1}
            same = split.episode_ids[1:] == split.episode_ids[:-1]
            np.testing.assert_array_equal(split.next_observations[:-1][same], split.observations[1:][same])
        assert len(data.train) == manifest["splits"]["train"]["transitions"]
        assert len(data.validation) == manifest["splits"]["validation"]["transitions"]
        assert data.train.expert.any() and (~data.train.expert).any()


def test_minari_format_is_readable_by_minari(small_datasets):
    from minari import MinariDataset

    layout, _ = small_datasets
    dataset = MinariDataset(str(layout.dataset("reach-v3") / "train"))
    assert dataset.total_episodes == 2
    episode = next(dataset.iterate_episodes())
    assert episode.observations.shape == (151, OBS_DIM)


def test_validation_split_is_disjoint_by_whole_episodes(small_datasets):
    layout, manifests = small_datasets
    for task in manifests:
        data = load_client_data(layout.dataset(task), task)
        assert not set(data.train.episode_ids) & set(data.validation.episode_ids)
        assert data.validation.expert.any() and (~data.validation.expert).any()


def test_split_fraction():
    class Ep:  # only the field split_episodes reads
        def __init__(self, expert):
            self.expert = expert

    episodes = [Ep(False)] * 10 + [Ep(True)] * 10
    splits = split_episodes(episodes, 0.2, seed=0)
    assert len(splits["validation"]) == 4 and len(splits["train"]) == 16
    assert sum(episodes[i].expert for i in splits["validation"]) == 2


def test_same_seed_same_arrays_different_seed_different():
    cfg = CollectSection(random_episodes=1, expert_episodes=1)
    a = episodes_to_transitions(collect_episodes("drawer-close-v3", cfg, seed=5, episode_steps=40))
    b = episodes_to_transitions(collect_episodes("drawer-close-v3", cfg, seed=5, episode_steps=40))
    c = episodes_to_transitions(collect_episodes("drawer-close-v3", cfg, seed=6, episode_steps=40))
    for name in ("observations", "actions", "rewards", "next_observations"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.actions, c.actions)


def test_expert_succeeds_far_more_than_random(small_datasets):
    _, manifests = small_datasets
    for manifest in manifests.values():
        assert manifest["success_rate"]["expert"] >= 50.0
        assert manifest["success_rate"]["random"] <= 50.0
        assert manifest["success_rate"]["expert"] > manifest["success_rate"]["random"]


def test_manifest_records_counts_seeds_versions(small_datasets):
    layout, _ = small_datasets
    manifest = json.loads((layout.dataset("reach-v3") / "manifest.json").read_text())
    assert manifest["random_episodes"] == 2 and manifest["expert_episodes"] == 2
    assert manifest["versions"]["metaworld"] == "3.1.1"
    assert isinstance(manifest["env_seed"], int)


def test_missing_and_wrong_task_dataset(small_datasets, tmp_path):
    layout, _ = small_datasets
    with pytest.raises(DataError, match="run `fdrl collect` first"):
        load_client_data(tmp_path / "nothing", "reach-v3")
    with pytest.raises(DataError, match="collected for 'reach-v3', not 'door-open-v3'"):
        load_client_data(layout.dataset("reach-v3"), "door-open-v3")
