"""Local training on real MetaWorld data lowers every objective; F_phi predicts held-out dynamics.

Learning rates 1e-3 to 3e-3 instead of the paper's 1e-4, so that a few hundred steps show clear progress.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from fdrl.config import CollectSection, RepresentationSection
from fdrl.data import collect_episodes, episodes_to_transitions, split_episodes
from fdrl.representation.local_training import ClientStack

FAST = RepresentationSection(learning_rate=3e-3)
ZERO = {"weight_temporal": 0.0, "weight_proportionality": 0.0, "weight_repeatability": 0.0,
        "weight_causality": 0.0, "weight_variance": 0.0, "weight_dynamics": 0.0, "weight_wrong_action": 0.0}
ALONE = {"temporal": "weight_temporal", "proportionality": "weight_proportionality",
         "repeatability": "weight_repeatability", "causality": "weight_causality", "variance": "weight_variance",
         "dynamics": "weight_dynamics", "wrong_action": "weight_wrong_action"}


@pytest.fixture(scope="module")
def drawer():
    """drawer-open-v3: 5 random + 5 noisy-expert episodes of 200 steps, split by whole episodes (1600 + 400)."""
    torch.set_num_threads(1)
    episodes = collect_episodes("drawer-open-v3", CollectSection(random_episodes=5, expert_episodes=5), 0,
                                episode_steps=200)
    splits = split_episodes(episodes, 0.2, 1)
    return episodes_to_transitions(episodes, splits["train"]), episodes_to_transitions(episodes, splits["validation"])


def test_the_full_objective_falls(drawer):
    train, _ = drawer
    history = ClientStack.create(FAST, [0]).train_round([train], 25, [0])[0]
    first, last = history[0], history[-1]
    for key in ("state_total", "variance", "causality", "dynamics"):
        assert last[key] < 0.7 * first[key], (key, first[key], last[key])
    # eq 7 starts near log 2 (cosines of nearly equal vectors) and moves little: it only has to fall
    for key in ("state_action_total", "wrong_action"):
        assert last[key] < first[key], (key, first[key], last[key])


@pytest.mark.parametrize("term", sorted(ALONE))
def test_each_objective_alone_falls(drawer, term):
    """Each of eq 1-4, the variance term, eq 6 and eq 7 is minimised when it is the only loss."""
    train, _ = drawer
    cfg = dataclasses.replace(FAST, **(ZERO | {ALONE[term]: 1.0}))
    history = ClientStack.create(cfg, [0]).train_round([train], 15, [0])[0]
    first, last = history[0][term], history[-1][term]
    assert last < (first - 0.01 if term == "wrong_action" else 0.9 * first), (first, last)


def test_dynamics_module_learns_to_use_the_action(drawer):
    """With E_theta frozen (every state weight 0), F_phi learns which action was taken: in-sample, the
    true action beats a permuted one in cosine (eq 7) for a clear majority of the training transitions."""
    train, _ = drawer
    frozen = {k: 0.0 for k in ZERO if k not in ("weight_dynamics", "weight_wrong_action")}
    stack = ClientStack.create(dataclasses.replace(FAST, observation_std_floor=0.01, **frozen), [0])
    before = stack.validation_diagnostics([train], [1])[0]["val_wrong_action_accuracy"]
    stack.train_round([train], 60, [0])
    after = stack.validation_diagnostics([train], [1])[0]["val_wrong_action_accuracy"]
    assert after > 0.7 and after > before + 0.15, (before, after)


def test_true_action_beats_a_permuted_one_on_validation(drawer):
    """On held-out episodes, cos(z_hat(s, a), z(s')) > cos(z_hat(s, a~), z(s')) for a clear majority."""
    train, validation = drawer
    stack = ClientStack.create(dataclasses.replace(FAST, learning_rate=1e-3), [0])
    before = stack.validation_diagnostics([validation], [1])[0]["val_wrong_action_accuracy"]
    stack.train_round([train], 15, [0])
    after = stack.validation_diagnostics([validation], [1])[0]["val_wrong_action_accuracy"]
    assert after > 0.6 and after > before + 0.1, (before, after)


@pytest.mark.xfail(strict=True, reason="measured, as in the DESIGN prototype: with the paper's objective F_phi does "
                   "not beat the trivial predictor z(s) on held-out episodes of a small dataset (MSE ratio 1.5-4.9 on "
                   "drawer-open, 1.0-2.4 on reach)")
def test_dynamics_beat_the_trivial_predictor_on_validation(drawer):
    train, validation = drawer
    stack = ClientStack.create(dataclasses.replace(FAST, learning_rate=1e-3), [0])
    stack.train_round([train], 15, [0])
    diagnostics = stack.validation_diagnostics([validation], [1])[0]
    assert diagnostics["val_mse_ratio"] < 1.0, diagnostics
