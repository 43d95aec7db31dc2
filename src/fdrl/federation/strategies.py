"""The server's round for each method, engine-free: validate replies, weigh them, average (eq 9-13).

- ``fdrl``: similarity weights from the clients' summaries (eq 9-12), then eq 13.
- ``fedavg``: equal weights, everything else identical (the similarity scores are still logged).
- ``centralized``: one client holding the pooled data; its parameters become the global ones.

Both engines call ``server_round`` with the replies sorted in config order; it returns the new global
parameters and the round log that the caller writes to ``pretrain/<method>/rounds/round_XXXX.json``.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from fdrl.config import FederationSection
from fdrl.errors import FederationError
from fdrl.federation.aggregation import (
    effective_clients,
    equal_weights,
    similarity_scores,
    similarity_weights,
    weighted_average,
)
from fdrl.federation.protocol import ClientReply
from fdrl.federation.validation import ReplySpec, update_distance, validate_reply


@dataclass
class RoundOutcome:
    """The new global parameters and the JSON-ready log of one round."""

    global_params: dict[str, np.ndarray]
    log: dict[str, Any]


def aggregation_weights(method: str, summaries: np.ndarray, cfg: FederationSection) -> np.ndarray:
    """The weights of one round's valid replies: eq 9-12 for ``fdrl``, 1/N otherwise."""
    if method == "fdrl":
        return similarity_weights(summaries, cfg.similarity_temperature, cfg.uniform_mix,
                                  cfg.similarity_normalisation)
    if method in ("fedavg", "centralized"):
        return equal_weights(len(summaries))
    raise ValueError(f"unknown pretraining method {method!r}")


def server_round(
    method: str,
    round_number: int,
    clients: list[str],
    replies: list[ClientReply],
    failures: Mapping[str, str],
    global_params: Mapping[str, np.ndarray],
    spec: ReplySpec,
    cfg: FederationSection,
) -> RoundOutcome:
    """Aggregate one round: exclude invalid, failed and missing replies, weigh the rest, average them.

    ``clients`` are all expected client ids in config order; ``failures`` maps a client id to why it
    sent no reply (an exception, a timeout). Raises ``FederationError`` when no reply is valid; the
    caller then keeps the last good global model.
    """
    by_client = {r.client: r for r in replies}
    claims = Counter(r.client for r in replies)
    excluded: dict[str, str] = {}
    valid: list[ClientReply] = []
    for client in clients:
        if client in failures:
            excluded[client] = f"failed: {failures[client]}"
        elif claims[client] > 1:  # an impostor or a duplicated node: which reply is genuine is unknowable
            excluded[client] = f"{claims[client]} replies claim to be this client"
        elif client not in by_client:
            excluded[client] = "no reply (timed out or lost)"
        else:
            problems = validate_reply(by_client[client], spec, global_params)
            if problems:
                excluded[client] = "invalid reply: " + "; ".join(problems)
            else:
                valid.append(by_client[client])
    for client in by_client:
        if client not in clients:
            excluded[client] = "unknown client id"
    if not valid:
        raise FederationError(
            f"round {round_number} of {method} pretraining got no valid client reply "
            f"({'; '.join(f'{c}: {why}' for c, why in excluded.items())}); the last good global model is kept, "
            f"fix the clients and rerun the same command to resume")

    summaries = np.stack([np.asarray(r.summary, np.float64) for r in valid])
    weights = aggregation_weights(method, summaries, cfg)
    scores = similarity_scores(summaries)
    new_global = weighted_average([r.arrays for r in valid], weights)

    index = {r.client: k for k, r in enumerate(valid)}
    log = {
        "round": round_number,
        "method": method,
        "clients": list(clients),
        "participants": [r.client for r in valid],
        "weights": [float(weights[index[c]]) if c in index else 0.0 for c in clients],
        "similarity": [float(scores[index[c]]) if c in index else None for c in clients],
        "similarity_spread": float(scores.max() - scores.min()),
        "effective_clients": effective_clients(weights),
        "excluded": excluded,
        "num_examples": {r.client: int(r.num_examples) for r in valid},
        "losses": {r.client: [{k: float(v) for k, v in epoch.items()} for epoch in r.losses] for r in valid},
        "summary_norms": {r.client: float(np.linalg.norm(r.summary)) for r in valid},
        # held-out F_phi after local training: MSE ratio to the trivial z(s') ~ z(s), wrong-action accuracy
        "diagnostics": {r.client: dict(r.diagnostics) for r in valid},
        # L2 distance of each valid update from the round's starting global encoder: what
        # federation.update_norm_bound is compared with (choose a bound from these)
        "update_distances": {r.client: update_distance(r.arrays, global_params) for r in valid},
    }
    return RoundOutcome(new_global, log)
