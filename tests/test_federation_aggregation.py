"""Eq 9-14 against hand-computed values, their invariants, reply validation and the server round."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fdrl.config import FederationSection
from fdrl.errors import FederationError
from fdrl.federation.aggregation import (
    effective_clients,
    interpolate,
    similarity_scores,
    similarity_weights,
    weighted_average,
)
from fdrl.federation.protocol import ClientReply, round_seed, shared_names
from fdrl.federation.strategies import server_round
from fdrl.federation.validation import ReplySpec, validate_reply

# Three summaries: e1 and e3 point the same way (e3 = 2 e1, eq 9 removes the scale), e2 is orthogonal.
E = np.array([[1.0, 0.0], [0.0, 1.0], [2.0, 0.0]])


def eq_9_to_12(summaries: np.ndarray, temperature: float, uniform_mix: float, zscore: bool = False) -> np.ndarray:
    """Eq 9-12 written out per client with Python floats (an implementation independent of the package's)."""
    unit = [[x / math.sqrt(sum(v * v for v in row)) for x in row] for row in summaries.tolist()]
    n, m = len(unit), len(unit[0])
    mean = [sum(row[j] for row in unit) / n for j in range(m)]
    norm = math.sqrt(sum(x * x for x in mean))
    sims = [sum(row[j] * mean[j] for j in range(m)) / norm for row in unit]
    if zscore:
        mu = sum(sims) / n
        sd = math.sqrt(sum((x - mu) ** 2 for x in sims) / n)
        sims = [(x - mu) / sd for x in sims]
    top = max(sims)
    exps = [math.exp((x - top) / temperature) for x in sims]
    return np.array([uniform_mix * e / sum(exps) + (1 - uniform_mix) / n for e in exps])


def test_the_reference_is_the_hand_computed_numbers():
    np.testing.assert_allclose(eq_9_to_12(E, 0.5, 0.5), [0.374235, 0.251529, 0.374235], atol=1e-6)
    np.testing.assert_allclose(eq_9_to_12(E, 1.0, 0.5, zscore=True), [0.402530, 0.194940, 0.402530], atol=1e-6)


def test_similarity_scores_by_hand():
    # normalised: [1,0], [0,1], [1,0]; mean [2/3, 1/3]; r = [2, 1] / sqrt(5); sim = <e~_i, r>
    np.testing.assert_allclose(similarity_scores(E), [2 / math.sqrt(5), 1 / math.sqrt(5), 2 / math.sqrt(5)],
                               rtol=1e-12)


def test_similarity_weights_by_hand():
    s1, s2 = 2 / math.sqrt(5), 1 / math.sqrt(5)
    T, alpha = 0.5, 0.5
    z = 2 * math.exp(s1 / T) + math.exp(s2 / T)
    expected = [alpha * math.exp(s / T) / z + (1 - alpha) / 3 for s in (s1, s2, s1)]
    np.testing.assert_allclose(similarity_weights(E, T, alpha), expected, rtol=1e-12)
    # by hand: exp(1.788854) = 5.98285, exp(0.894427) = 2.44600, softmax 0.415137 / 0.169725, then mixed
    np.testing.assert_allclose(similarity_weights(E, T, alpha), [0.374235, 0.251529, 0.374235], atol=1e-6)


def test_identical_summaries_give_uniform_weights():
    e = np.tile(np.array([[0.3, -1.2, 5.0, 0.01]]), (5, 1))
    np.testing.assert_allclose(similarity_weights(e, 0.01, 1.0), np.full(5, 0.2), rtol=1e-12)


def test_scaling_a_summary_changes_nothing():
    rng = np.random.default_rng(0)
    e = rng.normal(size=(4, 10))
    scaled = e * np.array([[1.0], [7.5], [1e-3], [42.0]])
    np.testing.assert_allclose(similarity_weights(scaled, 0.05, 0.7), similarity_weights(e, 0.05, 0.7), rtol=1e-12)


@pytest.mark.parametrize("temperature", [1e-3, 0.01, 1.0])
@pytest.mark.parametrize("uniform_mix", [0.0, 0.3, 0.5, 1.0])
def test_weights_sum_to_one_and_are_bounded_below(temperature, uniform_mix):
    rng = np.random.default_rng(1)
    e = rng.normal(size=(7, 136))
    w = similarity_weights(e, temperature, uniform_mix)
    assert w.shape == (7,)
    assert abs(w.sum() - 1.0) < 1e-12
    assert np.all(w >= (1 - uniform_mix) / 7 - 1e-15)


def test_low_temperature_concentrates_on_the_most_similar_client():
    w = similarity_weights(E, 1e-4, 1.0)
    np.testing.assert_allclose(w, [0.5, 0.0, 0.5], atol=1e-12)
    assert effective_clients(w) == pytest.approx(2.0)
    assert effective_clients(np.full(7, 1 / 7)) == pytest.approx(7.0)


def test_zero_summary_is_rejected():
    with pytest.raises(ValueError, match="non-zero"):
        similarity_weights(np.array([[1.0, 0.0], [0.0, 0.0]]), 1.0, 0.5)


def test_weighted_average_by_hand():
    a = {"w": np.array([[1.0, 2.0]], np.float32), "b": np.array([0.0], np.float32)}
    b = {"w": np.array([[3.0, 6.0]], np.float32), "b": np.array([4.0], np.float32)}
    out = weighted_average([a, b], np.array([0.25, 0.75]))
    np.testing.assert_array_equal(out["w"], np.array([[2.5, 5.0]], np.float32))
    np.testing.assert_array_equal(out["b"], np.array([3.0], np.float32))
    assert out["w"].dtype == np.float32
    with pytest.raises(ValueError):
        weighted_average([a, {"w": a["w"]}], np.array([0.5, 0.5]))


def test_interpolate_global_mix_one_zero_and_between():
    g = {"w": np.array([1.0, 1.0], np.float32)}
    local = {"w": np.array([3.0, -1.0], np.float32), "dyn": np.array([9.0], np.float32)}
    np.testing.assert_array_equal(interpolate(g, local, 1.0)["w"], g["w"])
    np.testing.assert_array_equal(interpolate(g, local, 0.0)["w"], local["w"])
    np.testing.assert_allclose(interpolate(g, local, 0.25)["w"], [0.25 * 1 + 0.75 * 3, 0.25 * 1 - 0.75], rtol=1e-7)
    assert set(interpolate(g, local, 0.5)) == {"w"}  # only the shared names are mixed


def test_shared_names_and_seeds():
    names = ["encoder.net.0.weight", "encoder.obs_mean", "encoder.obs_std", "dynamics.net.0.weight"]
    assert shared_names(names, False) == ["encoder.net.0.weight"]
    assert shared_names(names, True) == ["encoder.net.0.weight", "dynamics.net.0.weight"]
    assert round_seed(0, "reach-v3", 1) == round_seed(0, "reach-v3", 1)
    assert len({round_seed(0, "reach-v3", 1), round_seed(0, "reach-v3", 2), round_seed(0, "door-open-v3", 1),
                round_seed(1, "reach-v3", 1)}) == 4


# ----------------------------------------------------------------------------- validation and server round

GLOBAL = {"encoder.net.0.weight": np.zeros((2, 3), np.float32), "encoder.net.0.bias": np.zeros(2, np.float32)}
SPEC = ReplySpec.from_params(GLOBAL, summary_dim=3)


def _reply(client: str, value: float, summary=(1.0, 0.0, 0.0)) -> ClientReply:
    arrays = {k: np.full(v.shape, value, np.float32) for k, v in GLOBAL.items()}
    return ClientReply(client, arrays, np.array(summary, dtype=np.float64), [{"total": value}], 10)


def test_validate_reply_reports_each_problem():
    assert validate_reply(_reply("a", 1.0), SPEC) == []
    bad = _reply("a", 1.0)
    bad.arrays["encoder.net.0.weight"] = np.full((2, 3), np.nan, np.float32)
    bad.arrays["extra"] = np.zeros(1, np.float32)
    del bad.arrays["encoder.net.0.bias"]
    problems = validate_reply(bad, SPEC)
    assert any("NaN" in p for p in problems) and any("missing" in p for p in problems)
    assert any("unexpected" in p for p in problems)
    assert validate_reply(_reply("a", 1.0, summary=(1.0, 2.0)), SPEC)
    assert validate_reply(_reply("a", 1.0, summary=(0.0, 0.0, 0.0)), SPEC)
    assert validate_reply(_reply("a", 1.0, summary=(np.inf, 0.0, 0.0)), SPEC)
    wrong_dtype = _reply("a", 1.0)
    wrong_dtype.arrays["encoder.net.0.bias"] = np.zeros(2, np.float64)
    assert any("dtype" in p for p in validate_reply(wrong_dtype, SPEC))
    # norm bound: distance of all-ones from zeros over 8 entries is sqrt(8)
    bounded = ReplySpec.from_params(GLOBAL, 3, norm_bound=2.8)
    assert validate_reply(_reply("a", 1.0), bounded, GLOBAL)
    assert validate_reply(_reply("a", 1.0), ReplySpec.from_params(GLOBAL, 3, norm_bound=2.9), GLOBAL) == []


def test_server_round_excludes_bad_failed_and_missing_replies_and_renormalises():
    cfg = FederationSection(similarity_temperature=1.0, uniform_mix=0.5)
    clients = ["a", "b", "c", "d", "e"]
    bad = _reply("c", 5.0)
    bad.arrays["encoder.net.0.bias"][0] = np.inf
    replies = [_reply("a", 1.0), _reply("b", 3.0), bad, _reply("e", 100.0, summary=(0.0, 0.0, 0.0))]
    outcome = server_round("fedavg", 3, clients, replies, {"d": "RuntimeError: boom"}, GLOBAL, SPEC, cfg)
    log = outcome.log
    assert log["participants"] == ["a", "b"]
    assert log["weights"] == [0.5, 0.5, 0.0, 0.0, 0.0]
    assert set(log["excluded"]) == {"c", "d", "e"} and "boom" in log["excluded"]["d"]
    np.testing.assert_array_equal(outcome.global_params["encoder.net.0.weight"], np.full((2, 3), 2.0, np.float32))
    assert log["effective_clients"] == pytest.approx(2.0)
    assert log["similarity"][2] is None and log["similarity"][0] == pytest.approx(1.0)


@pytest.mark.parametrize("normalisation", ["none", "zscore"])
def test_server_round_fdrl_weights_match_eq_12_over_valid_replies(normalisation):
    cfg = FederationSection(similarity_temperature=0.5, uniform_mix=0.5, similarity_normalisation=normalisation)
    replies = [_reply("a", 1.0, (1, 0, 0)), _reply("b", 2.0, (0, 1, 0)), _reply("c", 4.0, (2, 0, 0))]
    outcome = server_round("fdrl", 1, ["a", "b", "c"], replies, {}, GLOBAL, SPEC, cfg)
    w = eq_9_to_12(E, 0.5, 0.5, zscore=normalisation == "zscore")
    np.testing.assert_allclose(outcome.log["weights"], w, rtol=1e-10)
    expected = np.float32(w[0] * 1.0 + w[1] * 2.0 + w[2] * 4.0)
    np.testing.assert_allclose(outcome.global_params["encoder.net.0.bias"], [expected, expected], rtol=1e-6)


def test_server_round_without_valid_replies_raises_one_clear_error():
    cfg = FederationSection()
    with pytest.raises(FederationError, match="no valid client reply") as info:
        server_round("fdrl", 2, ["a", "b"], [], {"a": "timeout"}, GLOBAL, SPEC, cfg)
    assert "\n" not in str(info.value) and "resume" in str(info.value)


# ----------------------------------------------------------------------------- scale-free (zscore) scores


def test_zscore_weights_by_hand():
    # sims 2/sqrt5, 1/sqrt5, 2/sqrt5: mean 5/(3 sqrt5), population std sqrt(2)/(3 sqrt5) -> z = 1/sqrt2, -sqrt2, 1/sqrt2
    T, alpha = 1.0, 0.5
    z = np.array([1 / math.sqrt(2), -math.sqrt(2), 1 / math.sqrt(2)])
    soft = np.exp(z / T) / np.exp(z / T).sum()
    np.testing.assert_allclose(similarity_weights(E, T, alpha, "zscore"), alpha * soft + (1 - alpha) / 3, rtol=1e-12)
    # by hand: e^0.707107 = 2.028115, e^-1.414214 = 0.243117, sum 4.299347; softmax 0.471726, 0.056547;
    # mixed with 1/3: 0.5 x 0.471726 + 1/6 = 0.402530, 0.5 x 0.056547 + 1/6 = 0.194940
    np.testing.assert_allclose(similarity_weights(E, T, alpha, "zscore"), [0.402530, 0.194940, 0.402530], atol=1e-6)


def test_zscore_is_eq12_with_the_temperature_times_the_rounds_std():
    rng = np.random.default_rng(3)
    e = rng.normal(size=(7, 136)) + 5.0  # nearly collinear summaries: sims close to 1, tiny spread
    std = similarity_scores(e).std()
    np.testing.assert_allclose(similarity_weights(e, 0.7, 0.5, "zscore"), similarity_weights(e, 0.7 * std, 0.5),
                               rtol=1e-10)
    # "none" is eq 12 exactly, and the default; zscore is eq 12 on the standardised scores
    np.testing.assert_allclose(similarity_weights(e, 0.01, 0.5, "none"), eq_9_to_12(e, 0.01, 0.5), rtol=1e-9)
    np.testing.assert_allclose(similarity_weights(e, 0.01, 0.5), eq_9_to_12(e, 0.01, 0.5), rtol=1e-9)
    np.testing.assert_allclose(similarity_weights(e, 0.7, 0.5, "zscore"), eq_9_to_12(e, 0.7, 0.5, zscore=True),
                               rtol=1e-9)


def test_zscore_weights_do_not_depend_on_the_spread_of_the_scores():
    from fdrl.federation.aggregation import standardise_scores

    sims = np.array([0.999, 0.998, 0.9995, 0.997, 0.9991])
    shrunk = 0.999 + (sims - 0.999) * 1e-3  # the same ranking, a thousand times less spread
    np.testing.assert_allclose(standardise_scores(shrunk), standardise_scores(sims), rtol=1e-6)
    assert np.allclose(standardise_scores(np.full(4, 0.9)), 0.0)  # equal scores: uniform weights, no division by 0
    np.testing.assert_allclose(similarity_weights(np.tile([[1.0, 2.0]], (4, 1)), 0.5, 1.0, "zscore"), 0.25)
    with pytest.raises(ValueError, match="normalisation"):
        similarity_weights(E, 1.0, 0.5, "rank")
