"""Eq 1-8 and the Gram fingerprint against values worked out by hand, plus their invariants."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fdrl.config import RepresentationSection
from fdrl.representation.dynamics import latent_dynamics_loss, state_action_losses, wrong_action_loss
from fdrl.representation.fingerprint import client_summary, gram_fingerprint
from fdrl.representation.priors import causality, proportionality, repeatability, temporal_coherence, variance
from tests.representation_reference import StateEncoder

E = math.e


def t(rows) -> torch.Tensor:
    return torch.tensor(rows, dtype=torch.float64)


# Two pairs (t1, t2), D = 2, A = 2. Hand values:
#   ||dz1||_2 = (5, 0), ||dz2||_2 = (1, 1); ||z2 - z1||^2 = (1, 0); ||a1 - a2||^2 = (0, 1).
Z1, Z2 = t([[0.0, 0.0], [1.0, 1.0]]), t([[1.0, 0.0], [1.0, 1.0]])
DZ1, DZ2 = t([[3.0, 4.0], [0.0, 0.0]]), t([[0.0, 1.0], [1.0, 0.0]])
A1, A2 = t([[0.0, 0.0], [1.0, 0.0]]), t([[0.0, 0.0], [0.0, 0.0]])


def test_temporal_coherence_by_hand():
    dz = t([[1.0, -2.0], [0.0, 0.5]])  # L1 norms 3 and 0.5
    a = t([[0.5, 0.0], [0.0, -0.25]])  # L1 norms 0.5 and 0.25; alpha = 2 -> kernels e^-1, e^-0.5
    expected = ((3 * E**-1) ** 2 + (0.5 * E**-0.5) ** 2) / 2
    assert temporal_coherence(dz, a, alpha=2.0).item() == pytest.approx(expected, rel=1e-12)


def test_proportionality_by_hand():
    # pair 1: (1 - 5)^2 * exp(0) = 16; pair 2: (1 - 0)^2 * exp(-10 * 1)
    expected = (16 + E**-10) / 2
    assert proportionality(DZ1, DZ2, A1, A2, beta=10.0).item() == pytest.approx(expected, rel=1e-12)


def test_repeatability_by_hand():
    # pair 1: ||(-3, -3)||^2 = 18, exp(-1), exp(0); pair 2: ||(1, 0)||^2 = 1, exp(0), exp(-10)
    expected = (18 * E**-1 + E**-10) / 2
    assert repeatability(Z1, Z2, DZ1, DZ2, A1, A2, beta=10.0).item() == pytest.approx(expected, rel=1e-12)


def test_causality_by_hand_and_reward_masked():
    assert causality(Z1, Z2, A1, A2, beta=10.0).item() == pytest.approx((E**-1 + E**-10) / 2, rel=1e-12)
    # Jonschkowski & Brock: only pairs with different rewards count; here pair 2 only
    mask = torch.tensor([False, True])
    assert causality(Z1, Z2, A1, A2, 10.0, pair_mask=mask).item() == pytest.approx(E**-10, rel=1e-12)
    assert causality(Z1, Z2, A1, A2, 10.0, pair_mask=torch.tensor([False, False])).item() == 0.0


def test_variance_by_hand():
    z = t([[0.0, 0.0], [2.0, 0.5]])  # unbiased variances 2 and 0.125
    expected = (max(0.0, 1 - math.sqrt(2 + 1e-4)) + (1 - math.sqrt(0.125 + 1e-4))) / 2
    assert variance(z, gamma=1.0, eps=1e-4).item() == pytest.approx(expected, rel=1e-12)


def test_latent_dynamics_by_hand():
    z_pred, z_next = t([[1.0, 0.0], [0.0, 0.0]]), t([[0.0, 0.0], [0.0, 2.0]])
    assert latent_dynamics_loss(z_pred, z_next).item() == pytest.approx((1 + 4) / 2, rel=1e-12)


def test_wrong_action_by_hand():
    z_next = t([[1.0, 0.0], [0.0, 1.0]])
    z_pred = t([[1.0, 0.0], [1.0, 1.0]])  # cosines with z_next: 1, 1/sqrt 2
    z_wrong = t([[0.0, 1.0], [1.0, 0.0]])  # cosines: 0, 0
    temperature, eps = 0.5, 1e-6

    def sigmoid(x):
        return 1 / (1 + math.exp(-x))

    expected = (-math.log(sigmoid(1 / 0.5) + eps) - math.log(sigmoid(2**-0.5 / 0.5) + eps)) / 2
    assert wrong_action_loss(z_pred, z_wrong, z_next, temperature, eps).item() == pytest.approx(expected, rel=1e-9)


def test_wrong_action_displacement_by_hand():
    # displacement: the cosines of z_hat - z(s) and z(s') - z(s); z(s) = (10, 10) for both samples
    z = t([[10.0, 10.0], [10.0, 10.0]])
    z_next = z + t([[1.0, 0.0], [0.0, 2.0]])
    z_pred = z + t([[3.0, 0.0], [1.0, 1.0]])  # change cosines with z(s') - z(s): 1, 1/sqrt 2
    z_wrong = z + t([[0.0, -1.0], [-1.0, 0.0]])  # cosines: 0, 0
    temperature, eps = 0.5, 1e-6

    def sigmoid(x):
        return 1 / (1 + math.exp(-x))

    expected = (-math.log(sigmoid(1 / 0.5) + eps) - math.log(sigmoid(2**-0.5 / 0.5) + eps)) / 2
    loss = wrong_action_loss(z_pred, z_wrong, z_next, temperature, eps, origin=z)
    assert loss.item() == pytest.approx(expected, rel=1e-9)


def test_state_action_losses_pick_the_configured_cosines():
    torch.manual_seed(0)
    z, z_pred, z_wrong, z_next = (torch.randn(8, 4, dtype=torch.float64) for _ in range(4))
    cfg = RepresentationSection(contrastive_temperature=0.3)
    for choice, origin in (("absolute", None), ("displacement", z)):
        cfg.wrong_action_cosine = choice
        terms = state_action_losses(z, z_pred, z_wrong, z_next, cfg)
        assert terms["wrong_action"].item() == wrong_action_loss(z_pred, z_wrong, z_next, 0.3, cfg.contrastive_eps,
                                                                 origin).item()
        assert terms["state_action_total"].item() == pytest.approx(
            (terms["dynamics"] + terms["wrong_action"]).item(), rel=1e-12)


def test_losses_over_a_stack_are_per_client_means():
    torch.manual_seed(0)
    z1, z2, dz1, dz2 = (torch.randn(3, 8, 4, dtype=torch.float64) for _ in range(4))
    a1, a2 = torch.randn(3, 8, 2, dtype=torch.float64), torch.randn(3, 8, 2, dtype=torch.float64)
    stacked = repeatability(z1, z2, dz1, dz2, a1, a2, 0.5)
    assert stacked.shape == (3,)
    for i in range(3):
        assert stacked[i].item() == pytest.approx(repeatability(z1[i], z2[i], dz1[i], dz2[i], a1[i], a2[i], 0.5).item())


# ----------------------------------------------------------------------------- invariants


def test_temporal_coherence_is_zero_for_a_constant_encoder():
    encoder = StateEncoder()
    with torch.no_grad():
        encoder.net[-1].weight.zero_()  # z(s) = bias for every s
    obs = torch.randn(16, 39)
    dz = encoder(obs + torch.randn(16, 39)) - encoder(obs)
    assert temporal_coherence(dz, torch.zeros(16, 4), alpha=2.0).item() == 0.0


def test_causality_is_one_for_identical_states_and_actions():
    z, a = torch.randn(32, 16), torch.rand(32, 4)
    assert causality(z, z.clone(), a, a.clone(), beta=10.0).item() == 1.0


def test_variance_is_zero_when_every_std_reaches_gamma():
    torch.manual_seed(0)
    z = 3.0 * torch.randn(256, 16)
    assert bool((z.std(0) >= 1.0).all())
    assert variance(z, gamma=1.0).item() == 0.0
    assert variance(torch.zeros(256, 16), gamma=1.0, eps=1e-4).item() == pytest.approx(1 - 0.01, rel=1e-6)


def test_wrong_action_loss_falls_as_the_true_cosine_rises():
    z_next = torch.tensor([[1.0, 0.0]])
    z_wrong = torch.tensor([[0.0, 1.0]])  # cosine 0
    angles = torch.linspace(math.pi, 0.0, 9)  # true-action cosine from -1 up to 1
    losses = [wrong_action_loss(torch.stack([torch.cos(x), torch.sin(x)]).unsqueeze(0), z_wrong, z_next, 0.1,
                                1e-6).item() for x in angles]
    assert all(later < earlier for earlier, later in zip(losses, losses[1:], strict=False))


def test_priors_handle_zero_deltas_without_nan_gradients():
    z = torch.zeros(4, 3, requires_grad=True)
    dz = z - z  # ||dz|| = 0, where the L2 norm has no derivative
    loss = proportionality(dz, dz, torch.zeros(4, 2), torch.zeros(4, 2), 10.0)
    loss.backward()
    assert torch.isfinite(z.grad).all()


# ----------------------------------------------------------------------------- fingerprints


def test_gram_fingerprint_by_hand():
    z = np.array([[1.0, 2.0], [3.0, 0.0]])  # Z^T Z / 2 = [[5, 1], [1, 2]]
    np.testing.assert_allclose(gram_fingerprint(z), [5.0, 1.0, 2.0])
    np.testing.assert_allclose(gram_fingerprint(-z), gram_fingerprint(z))  # sign-flip invariant
    assert gram_fingerprint(np.zeros((64, 16))).shape == (16 * 17 // 2,)


def test_client_summary_is_the_mean_over_batches():
    rng = np.random.default_rng(0)
    batches = rng.normal(size=(5, 64, 16))
    expected = np.mean([gram_fingerprint(b) for b in batches], axis=0)
    np.testing.assert_allclose(client_summary(batches), expected, rtol=1e-12)


def test_displacement_cosines_ignore_an_offset_that_flattens_the_absolute_ones():
    """A step of 1e-3 of ||z||: eq 7 as written is ln 2 to 1e-5 with a vanishing gradient; displacement is not."""
    torch.manual_seed(0)
    step = 1e-3 * torch.randn(64, 16, dtype=torch.float64)
    z = 1000.0 * torch.ones(64, 16, dtype=torch.float64) / 4.0  # ||z|| = 1000
    z_next, wrong_step = z + 1000.0 * step, 1000.0 * step[torch.randperm(64)]
    predicted_step = 1000.0 * (step + 1e-3 * torch.randn(64, 16, dtype=torch.float64))  # roughly right
    losses, gradients = {}, {}
    for name, origin in (("absolute", None), ("displacement", z)):
        z_pred = (z + predicted_step).requires_grad_()
        loss = wrong_action_loss(z_pred, z + wrong_step, z_next, 0.1, 1e-6, origin)
        loss.backward()
        losses[name], gradients[name] = loss.item(), float(z_pred.grad.norm())
    assert losses["absolute"] == pytest.approx(math.log(2), abs=1e-4)
    assert losses["displacement"] < 0.5 * math.log(2)
    shifted = wrong_action_loss(z + predicted_step + 7.0, z + wrong_step + 7.0, z_next + 7.0, 0.1, 1e-6, z + 7.0)
    assert shifted.item() == pytest.approx(losses["displacement"], rel=1e-9)
    assert gradients["displacement"] > 100 * gradients["absolute"]
