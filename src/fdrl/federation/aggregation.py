"""Similarity-weighted federated aggregation (section 3.4.2, eq 9-14), pure numpy, no engine.

The server turns the clients' summaries e_i into weights w_i (eq 9-12) and averages their encoder
parameters with them (eq 13); each client then mixes the broadcast global encoder into its own
(eq 14). The paper calls both mixing coefficients alpha; here they are ``uniform_mix`` (eq 12) and
``global_mix`` (eq 14), and the softmax temperature of eq 12 is ``similarity_temperature``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

Params = Mapping[str, np.ndarray]


def normalise_summaries(summaries: np.ndarray) -> np.ndarray:
    """Eq 9: each summary divided by its L2 norm, ``[N, m] -> [N, m]`` (float64)."""
    summaries = np.asarray(summaries, dtype=np.float64)
    if summaries.ndim != 2 or summaries.shape[0] == 0:
        raise ValueError(f"summaries must be a non-empty [N, m] array, got shape {summaries.shape}")
    norms = np.linalg.norm(summaries, axis=1, keepdims=True)
    if not np.all(norms > 0) or not np.all(np.isfinite(norms)):
        raise ValueError("every summary must have a finite, non-zero L2 norm (eq 9)")
    return summaries / norms


def reference_vector(normalised: np.ndarray) -> np.ndarray:
    """Eq 10: the normalised mean of the normalised summaries, ``[N, m] -> [m]``."""
    mean = np.asarray(normalised, dtype=np.float64).mean(axis=0)
    norm = np.linalg.norm(mean)
    if not norm > 0:
        raise ValueError("the mean of the normalised summaries is zero; eq 10 has no reference direction")
    return mean / norm


def similarity_scores(summaries: np.ndarray) -> np.ndarray:
    """Eq 9-11: sim_i = <e_i / ||e_i||, r~>, the cosine of each summary with the reference, ``[N]``."""
    normalised = normalise_summaries(summaries)
    return normalised @ reference_vector(normalised)


def softmax(scores: np.ndarray, temperature: float) -> np.ndarray:
    """exp(s_i / T) / sum_k exp(s_k / T), computed stably (max subtracted), in float64."""
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    logits = np.asarray(scores, dtype=np.float64) / temperature
    logits -= logits.max()
    exp = np.exp(logits)
    return exp / exp.sum()


def mix_with_uniform(weights: np.ndarray, uniform_mix: float) -> np.ndarray:
    """Eq 12's outer interpolation: alpha * weights + (1 - alpha) / N."""
    if not 0.0 <= uniform_mix <= 1.0:
        raise ValueError(f"uniform_mix must lie in [0, 1], got {uniform_mix}")
    weights = np.asarray(weights, dtype=np.float64)
    return uniform_mix * weights + (1.0 - uniform_mix) / len(weights)


SCORE_NORMALISATIONS = ("none", "zscore")


def standardise_scores(scores: np.ndarray) -> np.ndarray:
    """(sim_i - mean) / std over the round's clients (population std); all zeros when every score is equal.

    Softmax ignores the mean shift, so softmax(zscore(sim) / T) = softmax(sim / (T std)): eq 12 with a
    temperature that follows the round's spread of the scores.
    """
    scores = np.asarray(scores, dtype=np.float64)
    spread = scores.std()
    if not spread > 1e-12 * max(1.0, float(np.abs(scores).max(initial=0.0))):
        return np.zeros_like(scores)
    return (scores - scores.mean()) / spread


def similarity_weights(summaries: np.ndarray, temperature: float, uniform_mix: float,
                       normalisation: str = "none") -> np.ndarray:
    """Eq 9-12: aggregation weights ``[N]`` (summing to 1) from client summaries ``[N, m]``.

    ``temperature`` is T of eq 12's softmax, ``uniform_mix`` its alpha (1 = pure softmax, 0 = uniform).
    Every weight is at least ``(1 - uniform_mix) / N``. ``normalisation``: ``none`` is eq 12 as written;
    ``zscore`` standardises the scores over the round first (``standardise_scores``), so T counts in units of
    the round's std of sim_i.
    """
    if normalisation not in SCORE_NORMALISATIONS:
        raise ValueError(f"normalisation must be one of {SCORE_NORMALISATIONS}, got {normalisation!r}")
    scores = similarity_scores(summaries)
    if normalisation == "zscore":
        scores = standardise_scores(scores)
    return mix_with_uniform(softmax(scores, temperature), uniform_mix)


def equal_weights(n: int) -> np.ndarray:
    """FedAvg's weights: 1/N for each of ``n`` clients."""
    if n < 1:
        raise ValueError("equal_weights needs at least one client")
    return np.full(n, 1.0 / n)


def effective_clients(weights: np.ndarray) -> float:
    """The effective number of clients 1 / sum(w_i^2): N for uniform weights, 1 for a single client."""
    weights = np.asarray(weights, dtype=np.float64)
    return float(1.0 / np.sum(weights**2))


def weighted_average(param_sets: Sequence[Params], weights: np.ndarray) -> dict[str, np.ndarray]:
    """Eq 13: theta = sum_i w_i theta_i over dicts of arrays with identical names and shapes.

    Accumulates in float64 in client order and casts back to each array's dtype, so the same
    inputs give bit-identical outputs in every engine.
    """
    weights = np.asarray(weights, dtype=np.float64)
    if len(param_sets) == 0 or len(param_sets) != len(weights):
        raise ValueError(f"weighted_average needs one weight per parameter set, got {len(param_sets)} sets "
                         f"and {len(weights)} weights")
    names = list(param_sets[0])
    for params in param_sets[1:]:
        if list(params) != names:
            raise ValueError("every parameter set must hold the same names in the same order")
    out = {}
    for name in names:
        first = np.asarray(param_sets[0][name])
        total = np.zeros(first.shape, dtype=np.float64)
        for params, w in zip(param_sets, weights, strict=True):
            array = np.asarray(params[name])
            if array.shape != first.shape:
                raise ValueError(f"{name} has shape {array.shape} in one set and {first.shape} in another")
            total += w * array.astype(np.float64)
        out[name] = total.astype(first.dtype)
    return out


def interpolate(global_params: Params, local_params: Params, global_mix: float) -> dict[str, np.ndarray]:
    """Eq 14: theta_i <- alpha theta + (1 - alpha) theta_i for the names in ``global_params``.

    ``global_mix`` is alpha: 1 overwrites the local parameters with the global ones, 0 keeps them.
    Computed in float64 and cast back to the local dtype.
    """
    if not 0.0 <= global_mix <= 1.0:
        raise ValueError(f"global_mix must lie in [0, 1], got {global_mix}")
    out = {}
    for name, global_array in global_params.items():
        local = np.asarray(local_params[name])
        if global_mix == 1.0:
            out[name] = np.array(global_array, dtype=local.dtype)
        elif global_mix == 0.0:
            out[name] = np.array(local, copy=True)
        else:
            mixed = global_mix * np.asarray(global_array, np.float64) + (1.0 - global_mix) * local.astype(np.float64)
            out[name] = mixed.astype(local.dtype)
    return out
