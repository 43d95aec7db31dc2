"""Untrusted client updates at the server, engine-free: replies a hostile or broken client could send.

Complements ``tests/test_federation_aggregation.py`` (names, shapes, dtypes, NaN, summary, norm
bound) with replies that try to impersonate another client or smuggle in odd types, and checks by
hand that nothing of an excluded reply reaches the new global encoder.
"""

from __future__ import annotations

import numpy as np
import pytest

from fdrl.config import FederationSection
from fdrl.errors import FederationError
from fdrl.federation.protocol import ClientReply
from fdrl.federation.strategies import server_round
from fdrl.federation.validation import ReplySpec, update_distance, validate_reply

GLOBAL = {"encoder.net.0.weight": np.zeros((2, 3), np.float32), "encoder.net.0.bias": np.zeros(2, np.float32)}
SPEC = ReplySpec.from_params(GLOBAL, summary_dim=3)
CFG = FederationSection(similarity_temperature=1.0, uniform_mix=0.5)


def reply(client: str, value: float, summary=(1.0, 0.0, 0.0), num_examples=10) -> ClientReply:
    arrays = {k: np.full(v.shape, value, np.float32) for k, v in GLOBAL.items()}
    return ClientReply(client, arrays, np.array(summary, dtype=np.float64), [{"total": 0.0}], num_examples)


def test_two_replies_claiming_one_client_are_both_excluded():
    """An impostor sending a reply under client b's id must not replace (or join) b's update."""
    replies = [reply("a", 1.0), reply("b", 3.0), reply("b", 1000.0)]
    outcome = server_round("fedavg", 1, ["a", "b"], replies, {}, GLOBAL, SPEC, CFG)
    assert outcome.log["participants"] == ["a"] and outcome.log["weights"] == [1.0, 0.0]
    assert "2 replies claim to be this client" in outcome.log["excluded"]["b"]
    np.testing.assert_array_equal(outcome.global_params["encoder.net.0.weight"], np.ones((2, 3), np.float32))


def test_reply_under_an_unknown_client_id_is_logged_and_ignored():
    outcome = server_round("fedavg", 1, ["a", "b"], [reply("a", 1.0), reply("b", 3.0), reply("zz", 99.0)], {},
                           GLOBAL, SPEC, CFG)
    assert outcome.log["participants"] == ["a", "b"] and outcome.log["excluded"] == {"zz": "unknown client id"}
    np.testing.assert_array_equal(outcome.global_params["encoder.net.0.bias"], [2.0, 2.0])


@pytest.mark.parametrize("smuggle", ["list-arrays", "int-array", "nested-object", "scalar-summary", "string-count",
                                     "negative-count", "inf-summary", "2d-summary"])
def test_odd_types_are_problems_not_crashes(smuggle):
    bad = reply("a", 1.0)
    if smuggle == "list-arrays":
        bad.arrays = [np.zeros((2, 3), np.float32)]  # type: ignore[assignment]
    elif smuggle == "int-array":
        bad.arrays["encoder.net.0.bias"] = np.zeros(2, np.int32)
    elif smuggle == "nested-object":
        bad.arrays["encoder.net.0.bias"] = [0.0, 0.0]  # type: ignore[assignment]
    elif smuggle == "scalar-summary":
        bad.summary = 1.0  # type: ignore[assignment]
    elif smuggle == "string-count":
        bad.num_examples = "10"  # type: ignore[assignment]
    elif smuggle == "negative-count":
        bad.num_examples = -1
    elif smuggle == "inf-summary":
        bad.summary = np.array([np.inf, 1.0, 0.0])
    elif smuggle == "2d-summary":
        bad.summary = np.ones((1, 3))
    problems = validate_reply(bad, SPEC, GLOBAL)
    assert problems and all(isinstance(p, str) and "\n" not in p for p in problems)
    outcome = server_round("fedavg", 1, ["a", "b"], [bad, reply("b", 3.0)], {}, GLOBAL, SPEC, CFG)
    assert outcome.log["participants"] == ["b"] and "invalid reply" in outcome.log["excluded"]["a"]
    np.testing.assert_array_equal(outcome.global_params["encoder.net.0.bias"], [3.0, 3.0])


def test_norm_bound_excludes_a_scaled_update_by_hand():
    """Distance of all-v arrays from zeros over 8 entries is 8**0.5 * v; a bound of 10 passes v=3, not v=4."""
    assert update_distance(reply("a", 3.0).arrays, GLOBAL) == pytest.approx(8 ** 0.5 * 3)
    spec = ReplySpec.from_params(GLOBAL, 3, norm_bound=10.0)
    outcome = server_round("fedavg", 1, ["a", "b"], [reply("a", 3.0), reply("b", 4.0)], {}, GLOBAL, spec, CFG)
    assert outcome.log["participants"] == ["a"]
    assert "exceeds the bound 10" in outcome.log["excluded"]["b"]
    assert outcome.log["update_distances"] == {"a": pytest.approx(8 ** 0.5 * 3)}  # logged to choose a bound
    # finite but huge values (a model-replacement attempt) pass without a bound and are stopped with one
    huge = reply("b", 1e30)
    assert validate_reply(huge, SPEC, GLOBAL) == [] and validate_reply(huge, spec, GLOBAL)


def test_all_replies_bad_stops_the_round_with_every_reason():
    bad = reply("a", np.nan)
    with pytest.raises(FederationError) as info:
        server_round("fdrl", 4, ["a", "b"], [bad, reply("b", 1.0), reply("b", 2.0)], {}, GLOBAL, SPEC, CFG)
    message = str(info.value)
    assert "round 4" in message and "NaN" in message and "claim to be this client" in message and "\n" not in message
