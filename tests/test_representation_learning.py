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


def _train_and_validation(task: str):
    """5 random + 5 noisy-expert episodes of 200 steps of ``task``, split by whole episodes (1600 + 400)."""
    torch.set_num_threads(1)
    episodes = collect_episodes(task, CollectSection(random_episodes=5, expert_episodes=5), 0, episode_steps=200)
    splits = split_episodes(episodes, 0.2, 1)
    return episodes_to_transitions(episodes, splits["train"]), episodes_to_transitions(episodes, splits["validation"])


@pytest.fixture(scope="module")
def drawer():
    """drawer-open-v3, collected and split by ``_train_and_validation``."""
    return _train_and_validation("drawer-open-v3")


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


# F_phi vs the trivial predictor z(s) on held-out episodes: val MSE ratio E||z_hat - z'||^2 / E||z - z'||^2
# after 15 epochs at lr 1e-3, 3 init seeds each (measured; 5 random + 5 noisy-expert episodes of 200 steps,
# collection seed in brackets):
#   paper form, w_wa 1 (default)    drawer [0] 1.28-1.60, [1] 1.13-2.11, [2] 1.45-2.75; reach [0] 1.13-1.58,
#                                    [1] 1.85-2.57, [2] 1.72-2.35; window-open [0] 1.41-1.98 (train split 1.0-2.2)
#   residual form, w_wa 0.1         drawer [0] 0.86-0.89, [1] 0.87-1.52, [2] 0.98-1.03; reach [0] 0.93-0.95,
#                                    [1] 1.03-1.11, [2] 1.02-1.06;
#                                    window-open [0] 0.54-0.59, [1] 0.55-0.59, [2] 0.69-0.73
# Why the paper form loses: z(s') differs from z(s) by ~2-4% of z's spread (trivial MSE 0.01-0.06 vs
# std ~1 per dim), so F = MLP([z, a]) must learn the identity more precisely than that (paper form with
# w_wa 0: 1.1 jointly, 0.93 after 40 more epochs on a frozen encoder); and eq 7 at T = 0.1, weight 1,
# rewards exaggerated action sensitivity (cosines of nearly parallel vectors): on a frozen encoder 40
# more epochs make the ratio worse (paper 1.3 -> 3.9-5.7, residual 1.0 -> 8.2-8.7). The residual form
# with a small w_wa fixes both; the remaining margin is set by the learned z (a linear model on raw
# observations predicts s' - s to a ratio of 0.02-0.06 on the same held-out episodes), and random-action
# episodes stay near 1 (0.9-1.2) while expert ones reach 0.24-0.86, hence the data-seed dependence. A ridge
# fit of z' - z on [z, a, z (x) a] (train split) does no better on validation (0.74-1.33), so the limit is
# what the priors put into z, not F's optimisation; 10 + 10 episodes of 500 steps do not lift it (drawer
# and reach, seeds 1-2: residual 0.80-1.10, paper 1.08-2.09).
RESIDUAL = {"dynamics_form": "residual", "weight_wrong_action": 0.1}


@pytest.fixture(scope="module")
def window():
    """window-open-v3, collected and split like ``drawer``."""
    return _train_and_validation("window-open-v3")


def _held_out_dynamics(data, seed: int, **overrides) -> dict[str, float]:
    train, validation = data
    stack = ClientStack.create(dataclasses.replace(FAST, learning_rate=1e-3, **overrides), [seed])
    stack.train_round([train], 15, [seed])
    return stack.validation_diagnostics([validation], [1])[0]


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("task", ["drawer", "window"])
def test_residual_dynamics_beat_the_trivial_predictor_on_validation(request, task, seed):
    """Residual F_phi (z + MLP) with w_wa 0.1: z_hat(s, a) is closer to z(s') than z(s) is, on held-out
    episodes (measured 0.86-0.89 on drawer-open, 0.54-0.59 on window-open), and the true action still
    beats a permuted one in cosine for a majority (0.65-0.76)."""
    diagnostics = _held_out_dynamics(request.getfixturevalue(task), seed, **RESIDUAL)
    assert diagnostics["val_mse_ratio"] < 0.95, diagnostics
    assert diagnostics["val_wrong_action_accuracy"] > 0.6, diagnostics


@pytest.mark.xfail(strict=True, reason="measured (table above): with the paper's objective (F = MLP([z, a]), "
                   "w_wa 1, T 0.1) F_phi does not beat the trivial predictor z(s) on held-out episodes of a small "
                   "dataset (drawer-open 1.28-1.60 here; 1.1-2.8 over 3 collection seeds and 3 tasks)")
def test_dynamics_beat_the_trivial_predictor_on_validation(drawer):
    assert _held_out_dynamics(drawer, 0)["val_mse_ratio"] < 1.0
