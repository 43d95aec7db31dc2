"""Permutation tests, bootstrap intervals and performance profiles against hand-computed cases."""

import math

import numpy as np
import pytest

from fdrl.errors import DataError
from fdrl.evaluation.statistics import (
    AUC_DIFFERENCE,
    LOG_STD_RATIO,
    bootstrap_auc_difference,
    bootstrap_log_std_ratio,
    performance_profile,
    permutation_test,
    seed_auc,
    smallest_p_value,
    statistic,
)


def test_auc_difference_test_enumerates_the_six_splits_of_two_plus_two_seeds():
    # pooled [0, 1, 2, 3]; A's six possible pairs give differences -2, -1, 0, 0, 1, 2: |d| >= 2 twice
    a, b = np.array([[0.0], [1.0]]), np.array([[2.0], [3.0]])
    result = permutation_test(a, b, AUC_DIFFERENCE, window=1.0)
    assert result.exact and (result.splits, result.samples) == (6, 6)
    assert result.observed == pytest.approx(-2.0) and result.p_value == pytest.approx(2 / 6)
    assert result.min_p_value == pytest.approx(2 / 6) and not result.rejects(0.05)


def test_log_std_ratio_test_by_hand():
    # A = {0, 4}: std 2; B = {1, 2}: std 0.5 -> log 4. The other splits: {0,1}|{4,2} log(0.5/1), {0,2}|{4,1}
    # log(1/1.5) and their complements: only the observed split and its complement reach |log 4|
    a, b = np.array([[0.0], [4.0]]), np.array([[1.0], [2.0]])
    result = permutation_test(a, b, LOG_STD_RATIO, window=1.0, std_floor=0.1)
    assert result.observed == pytest.approx(math.log(4)) and result.p_value == pytest.approx(2 / 6)
    # the floor: B's seeds agree (std 0) -> log(2 / floor)
    assert statistic(LOG_STD_RATIO, a, np.array([[1.0], [1.0]]), window=1.0, std_floor=0.5) == pytest.approx(
        math.log(2 / 0.5))


def test_the_window_and_the_auc_are_table2s():
    curves = np.array([[0, 10, 20, 30, 40, 50, 60, 70, 80, 90], [0] * 10], dtype=float)
    assert seed_auc(curves, window=0.7).tolist() == pytest.approx([30.0, 0.0])  # mean of the first 7 checkpoints
    assert seed_auc(curves).tolist() == pytest.approx([45.0, 0.0])


def test_smallest_p_values_of_the_designs():
    assert smallest_p_value(3, 3) == pytest.approx(2 / 20)  # the 3-seed study cannot reach 0.05
    assert smallest_p_value(5, 5) == pytest.approx(2 / 252)
    assert smallest_p_value(10, 10, samples=9_999) == pytest.approx(1e-4)  # 184,756 splits: Monte Carlo
    assert smallest_p_value(2, 3) == pytest.approx(1 / 10)


def test_monte_carlo_p_counts_the_observed_split_and_separated_arms_reach_the_smallest_p():
    rng = np.random.default_rng(1)
    a = rng.normal(80, 1, (10, 8))
    b = rng.normal(20, 1, (10, 8))
    result = permutation_test(a, b, AUC_DIFFERENCE, window=1.0, samples=999, seed=3)
    assert not result.exact and result.samples == 999
    assert result.p_value == pytest.approx(1 / 1000) == pytest.approx(result.min_p_value)
    flipped = permutation_test(b, a, AUC_DIFFERENCE, window=1.0, samples=999, seed=3)
    assert flipped.observed == pytest.approx(-result.observed) and flipped.p_value == result.p_value


def test_the_error_rate_is_calibrated_under_the_null():
    """Exchangeable arms (5 + 5 seeds, exact, and 10 + 10 seeds, Monte Carlo): rejections at 5% stay at or
    below 5% (plus 3 binomial standard errors of the 400 simulated studies)."""
    rng = np.random.default_rng(7)
    for n, limit in ((5, 20_000), (10, 0)):
        for name in (LOG_STD_RATIO, AUC_DIFFERENCE):
            rejected = 0
            for k in range(400):
                data = np.clip(rng.normal(50, 20, (2 * n, 1)) + rng.normal(0, 10, (2 * n, 6)), 0, 100)
                test = permutation_test(data[:n], data[n:], name, window=1.0, samples=199, exact_limit=limit,
                                        seed=k)
                rejected += test.rejects(0.05)
            assert rejected / 400 <= 0.05 + 3 * math.sqrt(0.05 * 0.95 / 400), (n, name, rejected)


def test_the_std_ratio_interval_is_not_pinned_at_minus_100_percent():
    # two seeds per arm: the only resamples with two distinct seeds are the observed pair (in either order), so
    # the interval is the point estimate: A = {0, 4} (std 2) against B = {1, 2} (std 0.5) is +300%
    a, b = np.array([[0.0], [4.0]]), np.array([[1.0], [2.0]])
    point = bootstrap_log_std_ratio(a, b, window=1.0, samples=200)
    assert (point.estimate, point.low, point.high) == pytest.approx((300.0, 300.0, 300.0))
    assert point.left_out > 0  # about half of the resamples of 2 seeds repeat one
    # three similar seeds per arm: the old bootstrap put -100% in the interval for any data; here it stays off it
    rng = np.random.default_rng(0)
    a3 = rng.normal(50, 10, (3, 28))
    b3 = rng.normal(50, 10, (3, 28))
    interval = bootstrap_log_std_ratio(a3, b3, samples=2000)
    assert -100 < interval.low < interval.estimate < interval.high and interval.low > -80
    # an arm whose seeds never succeed: the floor bounds the change
    zero = bootstrap_log_std_ratio(np.zeros((3, 28)), b3, samples=500)
    assert zero.low > -100 and zero.high < 0 and zero.excludes_zero


def test_auc_difference_interval_by_hand():
    a, b = np.array([[10.0, 30.0], [20.0, 40.0]]), np.array([[0.0, 0.0], [0.0, 0.0]])
    interval = bootstrap_auc_difference(a, b, samples=500)  # A's AUCs 20, 30; B's 0, 0
    assert interval.estimate == pytest.approx(25.0)
    assert 20.0 <= interval.low <= interval.high <= 30.0 and interval.excludes_zero


def test_performance_profile_fractions_by_hand():
    scores = {"a": np.array([[0.0, 50.0], [100.0, 100.0]]), "b": np.array([[10.0, 10.0], [10.0, 10.0]])}
    profile = performance_profile(scores, [5.0, 25.0, 75.0], reps=200)
    # a: task 0 has 1 of 2 runs above 25, task 1 has 2 of 2 -> 0.75; above 75: 1/2 and 1/2
    assert profile["a"].fraction.tolist() == pytest.approx([0.75, 0.75, 0.5])
    assert profile["b"].fraction.tolist() == pytest.approx([1.0, 0.0, 0.0])
    assert np.all(profile["a"].low <= profile["a"].fraction) and np.all(profile["a"].fraction <= profile["a"].high)


def test_bad_input_is_a_one_line_error():
    with pytest.raises(DataError, match="same steps"):
        permutation_test(np.zeros((3, 4)), np.zeros((3, 5)))
    with pytest.raises(DataError, match="unknown test statistic"):
        permutation_test(np.zeros((3, 4)), np.zeros((3, 4)), "median")


def test_power_model_by_hand():
    from fdrl.evaluation.power import PowerPoint, detectable_change, power_at, power_at_change, seed_model, simulate_arm

    success = np.array([[40.0, 50.0, 50.0, 40.0], [60.0, 70.0, 70.0, 60.0]])
    model = seed_model(success, "x", window=1.0, smooth=1)
    assert model.mean.tolist() == pytest.approx([0.5, 0.6, 0.6, 0.5])
    np.testing.assert_allclose(model.deviations, [[-0.1] * 4, [0.1] * 4])
    assert model.measured_mean_seed_std == pytest.approx(10.0)
    rng = np.random.default_rng(0)
    # no seed variation (r = 0) and 1000 episodes: every seed is the mean curve up to binomial noise (sd <= 1.6)
    flat = simulate_arm(model, 0.0, 50, 1000, rng)
    assert np.abs(flat.mean(axis=0) - [50, 60, 60, 50]).max() < 1.5
    # r = 1: a Gaussian with the seeds' sample covariance, 0.1 (g2 - g1): sd sqrt(0.02) = 14.1 points (the measured
    # ddof=0 std of two seeds, 10, is its biased estimate), plus binomial variance p(1 - p) / 1000 (~2.4 points^2)
    same = simulate_arm(model, 1.0, 4000, 1000, rng)
    assert same.std(axis=0).mean() == pytest.approx(np.sqrt(200 + 2.4), rel=0.03)
    assert simulate_arm(model, 0.5, 4000, 1000, rng).std(axis=0).mean() == pytest.approx(np.sqrt(50 + 2.4), rel=0.03)
    points = [PowerPoint(0.9, -10.0, 0.2, 100), PowerPoint(0.5, -40.0, 0.6, 100), PowerPoint(0.2, -70.0, 1.0, 100)]
    assert detectable_change(points) == pytest.approx(-55.0)  # halfway from 0.6 to 1.0 power
    assert power_at_change(points, -25.0) == pytest.approx(0.4) and math.isnan(power_at_change(points, -90.0))
    null = power_at(model, 1.0, 5, 10, simulations=60, permutations=99)
    assert null.power <= 0.05 + 3 * math.sqrt(0.05 * 0.95 / 60)  # the test's level, not power
