"""Shared fixtures: small real MetaWorld datasets, made once per test session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def small_collect_cfg():
    from fdrl.config import CollectSection

    return CollectSection(random_episodes=2, expert_episodes=2, validation_fraction=0.5)


@pytest.fixture(scope="session")
def small_datasets(tmp_path_factory, small_collect_cfg):
    """Minari datasets of two tasks (2 random + 2 expert episodes of 150 steps) in a real run directory."""
    from fdrl.data import collect_client
    from fdrl.layout import RunLayout

    layout = RunLayout(tmp_path_factory.mktemp("run"))
    manifests = {}
    for task in ("reach-v3", "drawer-close-v3"):
        manifests[task] = collect_client(task, small_collect_cfg, 0, layout.dataset(task), episode_steps=150)
    return layout, manifests


def pytest_collection_modifyitems(config, items):
    """Tests marked ``cuda`` run only where torch sees a CUDA device (benchmarks/device_check.sh runs them)."""
    cuda = [item for item in items if item.get_closest_marker("cuda")]
    if not cuda:
        return
    import torch

    if not torch.cuda.is_available():
        skip = pytest.mark.skip(reason="needs a CUDA device (torch.cuda.is_available() is False)")
        for item in cuda:
            item.add_marker(skip)
