"""Evaluation metrics against hand-computed values (Table 2, CIs, Fig. 5 weight matrix, rliable IQM)."""

import math

import numpy as np
import pytest

from fdrl.errors import DataError
from fdrl.evaluation.metrics import (
    aggregate_across_tasks,
    effective_clients_per_round,
    mean_ci,
    relative_change,
    saturated,
    similarity_spread,
    stability,
    weight_matrix,
    window_length,
)


def test_window_holds_28_of_40_checkpoints():
    assert window_length(40, 0.7) == 28
    assert window_length(10, 0.7) == 7
    assert window_length(3, 0.1) == 1
    assert window_length(5, 1.0) == 5


def test_constant_std_c_over_40_checkpoints_gives_auc_of_std_28c():
    c = 7.5
    base = np.linspace(0, 90, 40)
    success = np.stack([base - c, base + c])  # population std across the two seeds is c everywhere
    s = stability(success)
    assert s.window_checkpoints == 28
    assert s.mean_seed_std == pytest.approx(c)
    assert s.auc_of_std == pytest.approx(28 * c)
    assert s.final_success == pytest.approx(90.0)


def test_std_of_auc_differs_from_auc_of_std():
    # two seeds that cross: they disagree at every checkpoint but have the same area
    success = np.array([[0.0, 100.0], [100.0, 0.0]])
    s = stability(success, window=1.0)
    assert s.mean_seed_std == pytest.approx(50.0)
    assert s.auc_of_std == pytest.approx(100.0)
    assert s.std_of_auc == pytest.approx(0.0)
    # seeds with a constant offset: per checkpoint std 10, areas 0+0+0=0 vs 20*3=60 -> std 30
    offset = np.array([[0.0, 0.0, 0.0], [20.0, 20.0, 20.0]])
    t = stability(offset, window=1.0)
    assert t.auc_of_std == pytest.approx(30.0)
    assert t.std_of_auc == pytest.approx(30.0)
    t1 = stability(offset, window=1.0, ddof=1)
    assert t1.mean_seed_std == pytest.approx(10 * math.sqrt(2))
    assert t1.std_of_auc == pytest.approx(30 * math.sqrt(2))


def test_window_excludes_late_checkpoints_and_final_uses_whole_curve():
    success = np.array([[0.0, 0.0, 0.0, 10.0], [0.0, 0.0, 0.0, 90.0]])
    s = stability(success, window=0.75)
    assert s.window_checkpoints == 3
    assert s.mean_seed_std == 0.0
    assert s.final_success == pytest.approx(50.0)


def test_one_seed_has_zero_std_with_ddof0_and_nan_with_ddof1():
    assert stability(np.array([[10.0, 20.0, 30.0]])).mean_seed_std == 0.0
    assert math.isnan(stability(np.array([[10.0, 20.0, 30.0]]), ddof=1).mean_seed_std)


def test_bad_shape_is_a_data_error():
    with pytest.raises(DataError):
        stability(np.array([1.0, 2.0]))


@pytest.mark.parametrize("method", ["t", "bootstrap"])
def test_ci_of_a_constant_curve_has_zero_width(method):
    success = np.full((3, 6), 42.0)
    mean, low, high = mean_ci(success, method)
    np.testing.assert_allclose(mean, 42.0)
    np.testing.assert_allclose(low, 42.0)
    np.testing.assert_allclose(high, 42.0)


def test_t_ci_matches_hand_computation():
    # seeds 0, 10, 20: mean 10, sample std 10, t_{0.975,2} = 4.302653 -> half width 4.302653 * 10 / sqrt(3)
    success = np.array([[0.0], [10.0], [20.0]])
    mean, low, high = mean_ci(success, "t")
    half = 4.302652729911275 * 10 / math.sqrt(3)
    assert mean[0] == pytest.approx(10.0)
    assert low[0] == pytest.approx(10 - half)
    assert high[0] == pytest.approx(10 + half)


def test_bootstrap_ci_matches_the_exact_resampling_distribution():
    # seeds 0, 0, 0, 100: a resample's mean is 25 k with k ~ Binomial(4, 1/4) -> P(k=0) = 0.316, P(k<=2) = 0.949,
    # P(k<=3) = 0.996: the 2.5% quantile is 0 and the 97.5% quantile 75 (2000 draws: ~100 counts from either edge)
    success = np.array([[0.0, 100.0], [0.0, 100.0], [0.0, 100.0], [100.0, 0.0]])
    mean, low, high = mean_ci(success, "bootstrap", bootstrap_samples=2000)
    np.testing.assert_array_equal(mean, [25.0, 75.0])
    np.testing.assert_array_equal(low, [0.0, 25.0])
    np.testing.assert_array_equal(high, [75.0, 100.0])


def test_bootstrap_ci_equals_an_independent_loop_over_the_same_draws():
    rng = np.random.default_rng(1)
    success = rng.uniform(0, 100, size=(5, 4))
    mean, low, high = mean_ci(success, "bootstrap", bootstrap_samples=500, seed=7)
    draws = np.random.default_rng(7).integers(0, 5, size=(500, 5))
    for j in range(4):
        means = sorted(float(np.mean([success[i, j] for i in row])) for row in draws)
        # numpy's default percentile: linear interpolation at rank q (n - 1)
        for q, got in ((0.025, low[j]), (0.975, high[j])):
            rank = q * (len(means) - 1)
            lo = int(math.floor(rank))
            want = means[lo] + (rank - lo) * (means[min(lo + 1, len(means) - 1)] - means[lo])
            assert got == pytest.approx(want, rel=1e-12)
    assert np.all(high - low > 0)


def test_ci_of_one_seed_is_undefined():
    _, low, high = mean_ci(np.array([[1.0, 2.0]]))
    assert np.all(np.isnan(low)) and np.all(np.isnan(high))


def test_weight_matrix_rows_sorted_and_columns_sum_to_one():
    weights = np.array([[1.0, 2.0, 7.0], [0.2, 0.3, 0.5], [3.0, 3.0, 4.0]])  # 3 rounds x 3 clients
    W, rows = weight_matrix(weights, ["a", "b", "c"])
    assert W.shape == (3, 3)  # clients x rounds
    np.testing.assert_allclose(W.sum(axis=0), 1.0)
    means = W.mean(axis=1)
    assert np.all(np.diff(means) <= 0)
    assert rows == ["c", "b", "a"]
    np.testing.assert_allclose(W[:, 0], [0.7, 0.2, 0.1])


def test_weight_matrix_rejects_wrong_shape_and_negative_weights():
    with pytest.raises(DataError):
        weight_matrix(np.ones((2, 3)), ["a", "b"])
    with pytest.raises(DataError):
        weight_matrix(np.array([[1.0, -1.0]]), ["a", "b"])


def test_effective_clients_and_similarity_spread():
    weights = np.array([[0.25, 0.25, 0.25, 0.25], [1.0, 0.0, 0.0, 0.0], [0.5, 0.5, 0.0, 0.0]])
    np.testing.assert_allclose(effective_clients_per_round(weights), [4.0, 1.0, 2.0])
    np.testing.assert_allclose(similarity_spread(np.array([[0.9, 0.95, 0.99], [0.5, 0.5, 0.5]])), [0.09, 0.0])


def test_relative_change_and_saturation():
    assert relative_change(7.72, 20.11) == pytest.approx(100 * (7.72 - 20.11) / 20.11)
    assert math.isnan(relative_change(1.0, 0.0))
    early = np.array([[100.0, 100, 100, 100, 100, 100, 100, 100]])
    late = np.array([[0.0, 0, 0, 0, 0, 0, 100, 100]])
    assert saturated({"a": early, "b": early}, 95.0)
    assert not saturated({"a": early, "b": late}, 95.0)


def test_rliable_iqm_of_hand_made_scores():
    # 4 runs x 2 tasks; IQM trims the lowest and highest 25% of the 8 scores: mean of the middle four
    scores = np.array([[0.0, 10.0], [20.0, 30.0], [40.0, 50.0], [60.0, 70.0]])
    out = aggregate_across_tasks({"m": scores, "const": np.full((3, 2), 5.0)}, reps=200)
    assert out["m"].iqm == pytest.approx(np.mean([20.0, 30.0, 40.0, 50.0]))
    assert out["m"].mean == pytest.approx(35.0)
    # every stratified resample draws 4 of the task's runs: its IQM lies between the IQM of the smallest possible
    # draw (the lowest run of each task, 4 times: 0, 10) and of the largest (60, 70); strictly inside for 200 draws
    assert 5.0 <= out["m"].iqm_low < out["m"].iqm < out["m"].iqm_high <= 65.0
    assert out["const"].iqm_low == pytest.approx(5.0) and out["const"].iqm_high == pytest.approx(5.0)
    again = aggregate_across_tasks({"m": scores}, reps=200)
    assert again["m"].iqm_low == out["m"].iqm_low  # seeded: reproducible


@pytest.mark.parametrize("statistic", ["mean_seed_std", "std_of_auc"])
def test_change_interval_of_identical_methods_contains_zero(statistic):
    from fdrl.evaluation.metrics import change_interval

    curves = np.random.default_rng(1).uniform(0, 100, size=(5, 40))
    ci = change_interval(curves, curves.copy(), statistic, samples=2000, seed=0)
    assert ci.estimate == pytest.approx(0.0)
    assert ci.low < 0 < ci.high and not ci.excludes_zero
    assert ci.samples == 2000


@pytest.mark.parametrize("statistic", ["mean_seed_std", "std_of_auc"])
def test_change_interval_of_a_noiseless_method_against_a_noisy_one_is_negative(statistic):
    from fdrl.evaluation.metrics import change_interval

    ramp = np.linspace(0, 100, 40)
    steady = np.tile(ramp, (3, 1))  # 0 std at every checkpoint
    noisy = np.clip(ramp + np.array([[-20.0], [0.0], [25.0]]), 0, 100)  # seeds differ everywhere
    ci = change_interval(steady, noisy, statistic, samples=1000, seed=3)
    assert ci.estimate == pytest.approx(-100.0)
    assert ci.high < 0 and ci.excludes_zero
    assert 0 < ci.left_out < ci.samples  # resamples drawing one noisy seed 3 times have std 0: left out
    again = change_interval(steady, noisy, statistic, samples=1000, seed=3)
    assert (again.low, again.high) == (ci.low, ci.high)  # seeded


def test_change_interval_needs_two_seeds():
    from fdrl.evaluation.metrics import change_interval

    ci = change_interval(np.ones((1, 10)), np.ones((3, 10)), "mean_seed_std")
    assert math.isnan(ci.low) and math.isnan(ci.high) and not ci.excludes_zero
