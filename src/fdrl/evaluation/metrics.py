"""Evaluation metrics as pure numpy functions (section 4.3-4.5 of the paper).

``stability`` (Table 2, section 4.4), ``mean_ci`` (Fig. 4's bands), ``aggregate_across_tasks`` (rliable's IQM,
Agarwal et al. 2021: an addition), ``change_interval`` (is F-DRL's change against FedAvg more than noise?) and
the aggregation weight analysis of section 4.5 (Fig. 5). Success rates are in percent; curves are arrays
``[seeds, checkpoints]``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from fdrl.errors import DataError


@dataclass(frozen=True)
class Stability:
    """Table 2's numbers for one (method, task)."""

    final_success: float
    """mean over seeds of the success at the last checkpoint (%)."""
    mean_seed_std: float
    """std across seeds at each checkpoint, averaged over the window (%)."""
    auc_of_std: float
    """sum over the window of the per-checkpoint std across seeds: Table 2's "AUC Std" (= 28 x mean_seed_std)."""
    std_of_auc: float
    """std across seeds of each seed's area under its curve over the window: the text's definition."""
    window_checkpoints: int
    """how many checkpoints the window holds."""


def window_length(n_checkpoints: int, window: float) -> int:
    """Checkpoints in the first ``window`` fraction of ``n_checkpoints`` (28 of 40 at 0.7); at least one."""
    if n_checkpoints < 1:
        raise DataError("a learning curve needs at least one checkpoint; run `fdrl train` first")
    return int(min(max(np.floor(window * n_checkpoints + 1e-9), 1), n_checkpoints))


def as_curves(success: np.ndarray, name: str = "") -> np.ndarray:
    """``success`` as float64 ``[seeds, checkpoints]`` (at least one of each), else a one-line ``DataError``."""
    curves = np.asarray(success, dtype=np.float64)
    if curves.ndim != 2 or curves.shape[0] < 1 or curves.shape[1] < 1:
        owner = f"{name}'s " if name else ""
        raise DataError(f"{owner}success curves must be [seeds, checkpoints], got shape {curves.shape}")
    return curves


def mean_seed_std(head: np.ndarray, ddof: int) -> np.ndarray:
    """Mean over checkpoints of the std across seeds, for ``head`` [..., seeds, checkpoints]."""
    return head.std(axis=-2, ddof=ddof).mean(axis=-1)


def percentile_interval(values: np.ndarray, confidence: float, axis: int | None = None) -> np.ndarray:
    """The central ``confidence`` percentile interval ``[low, high]`` of ``values`` (along ``axis``)."""
    tail = (1 - confidence) / 2 * 100
    return np.percentile(values, [tail, 100 - tail], axis=axis)


@contextmanager
def seeded_global_rng(seed: int) -> Iterator[None]:
    """rliable draws from numpy's global RNG: seed it for the block, then restore its state."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def stability(success: np.ndarray, window: float = 0.7, ddof: int = 0) -> Stability:
    """Table 2's stability metrics of ``success`` [seeds, checkpoints] in percent (section 4.4).

    Over the first ``window`` fraction of checkpoints (the paper's 70%): ``mean_seed_std`` is the
    across-seed std (``ddof``: 0 = population std, our documented default; 1 = sample std) at each
    checkpoint averaged over the window; ``auc_of_std`` is its sum over the window (the number Table 2
    prints as "AUC Std": 28.0 x Mean Seed Std in every row); ``std_of_auc`` is the across-seed std of each
    seed's area under its curve (sum of success over the window, the same units), which is what the
    text defines. ``final_success`` is the seed mean at the last checkpoint of the whole curve.
    With one seed every std is 0 (ddof=0) or NaN (ddof=1).
    """
    curves = as_curves(success)
    n = window_length(curves.shape[1], window)
    head = curves[:, :n]
    per_checkpoint_std = _std(head, ddof)
    per_seed_auc = head.sum(axis=1)
    return Stability(
        final_success=float(curves[:, -1].mean()),
        mean_seed_std=float(per_checkpoint_std.mean()),
        auc_of_std=float(per_checkpoint_std.sum()),
        std_of_auc=float(_std(per_seed_auc[:, None], ddof)[0]),
        window_checkpoints=n,
    )


def _std(values: np.ndarray, ddof: int) -> np.ndarray:
    """Std over axis 0; NaN where fewer than ddof + 1 rows (instead of numpy's warning)."""
    if values.shape[0] <= ddof:
        return np.full(values.shape[1:], np.nan)
    return values.std(axis=0, ddof=ddof)


def mean_ci(
    success: np.ndarray,
    method: str = "t",
    confidence: float = 0.95,
    bootstrap_samples: int = 2000,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean curve over seeds and its ``confidence`` interval per checkpoint: ``(mean, low, high)``.

    ``t``: mean +- t_{(1+c)/2, n-1} s / sqrt(n) with the sample std s (Fig. 4's "95% confidence
    intervals" over three seeds). ``bootstrap``: percentile interval of the seed mean over
    ``bootstrap_samples`` resamples of the seeds. With one seed the interval is undefined (NaN).
    """
    from scipy import stats

    curves = as_curves(success)
    n = curves.shape[0]
    mean = curves.mean(axis=0)
    if n < 2:
        nan = np.full_like(mean, np.nan)
        return mean, nan, nan.copy()
    if method == "t":
        half = stats.t.ppf((1 + confidence) / 2, df=n - 1) * curves.std(axis=0, ddof=1) / np.sqrt(n)
        return mean, mean - half, mean + half
    if method == "bootstrap":
        rng = np.random.default_rng(seed)
        idx = rng.integers(0, n, size=(bootstrap_samples, n))
        low, high = percentile_interval(curves[idx].mean(axis=1), confidence, axis=0)
        return mean, np.minimum(low, mean), np.maximum(high, mean)
    raise DataError(f"unknown CI method {method!r}; set report.ci_method to t or bootstrap")


@dataclass(frozen=True)
class Aggregate:
    """Across-task aggregate of one method's scores with stratified-bootstrap 95% intervals."""

    iqm: float
    iqm_low: float
    iqm_high: float
    mean: float
    mean_low: float
    mean_high: float
    runs: int
    tasks: int


def aggregate_across_tasks(
    scores: dict[str, np.ndarray], reps: int = 2000, seed: int = 0, confidence: float = 0.95
) -> dict[str, Aggregate]:
    """IQM and mean across tasks per method with ``rliable``'s stratified bootstrap (Agarwal et al. 2021).

    ``scores[method]`` is ``[runs, tasks]`` (e.g. final success per seed and task). The bootstrap resamples
    runs within each task (``seeded_global_rng``).
    """
    from rliable import library, metrics

    def both(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])

    clean = {m: np.asarray(s, dtype=np.float64) for m, s in scores.items() if np.asarray(s).size}
    with seeded_global_rng(seed):
        points, intervals = library.get_interval_estimates(clean, both, reps=reps,
                                                           confidence_interval_size=confidence)
    out = {}
    for m, s in clean.items():
        p, ci = points[m], intervals[m]
        out[m] = Aggregate(iqm=float(p[0]), iqm_low=float(ci[0, 0]), iqm_high=float(ci[1, 0]),
                           mean=float(p[1]), mean_low=float(ci[0, 1]), mean_high=float(ci[1, 1]),
                           runs=s.shape[0], tasks=s.shape[1])
    return out


def weight_matrix(weights: np.ndarray, clients: list[str]) -> tuple[np.ndarray, list[str]]:
    """Fig. 5's matrix: ``weights`` [rounds, clients] -> [clients, rounds], each round normalised to sum 1,
    rows sorted by mean weight over rounds, descending (section 4.5). Returns the matrix and row labels."""
    W = np.asarray(weights, dtype=np.float64)
    if W.ndim != 2 or W.shape[1] != len(clients):
        raise DataError(f"weights must be [rounds, {len(clients)} clients], got shape {W.shape}")
    totals = W.sum(axis=1, keepdims=True)
    if np.any(totals <= 0) or np.any(W < 0):
        raise DataError("aggregation weights must be non-negative with a positive sum in every round")
    W = W / totals
    order = np.argsort(-W.mean(axis=0), kind="stable")
    return W[:, order].T, [clients[i] for i in order]


def effective_clients_per_round(weights: np.ndarray) -> np.ndarray:
    """Effective number of clients 1 / sum_i w_i^2 per round of ``weights`` [rounds, clients] (normalised first):
    N for uniform weights, 1 when one client gets all the weight."""
    W = np.asarray(weights, dtype=np.float64)
    W = W / W.sum(axis=1, keepdims=True)
    return 1.0 / np.square(W).sum(axis=1)


def similarity_spread(similarity: np.ndarray) -> np.ndarray:
    """Spread max_i sim_i - min_i sim_i of the similarity scores (eq 11) per round of ``similarity`` [rounds, N];
    NaN entries (clients excluded from a round) are ignored."""
    S = np.asarray(similarity, dtype=np.float64)
    return np.nanmax(S, axis=1) - np.nanmin(S, axis=1)


def relative_change(value: float, reference: float) -> float:
    """(value - reference) / |reference| in percent; NaN when the reference is 0."""
    if not np.isfinite(reference) or reference == 0:
        return float("nan")
    return 100.0 * (value - reference) / abs(reference)


def excludes_zero(low: float, high: float) -> bool:
    """True when the finite interval [low, high] lies wholly above or below 0."""
    return bool(np.isfinite(low) and np.isfinite(high) and (high < 0 or low > 0))


STABILITY_STATISTICS = ("mean_seed_std", "std_of_auc")
"""The std metrics of Table 2 that ``change_interval`` bootstraps (``auc_of_std`` = window x mean_seed_std)."""


@dataclass(frozen=True)
class Interval:
    """A percentile-bootstrap interval of an effect of one arm (ours) against another (the reference)."""

    estimate: float
    """the effect of the observed seeds."""
    low: float
    high: float
    samples: int
    """resamples drawn."""
    left_out: int = 0
    """resamples redrawn or left out: ``change_interval``'s where the reference's statistic is 0 (the change is
    undefined), ``statistics.bootstrap_log_std_ratio``'s where an arm had fewer than two distinct seeds."""
    unit: str = "%"

    @property
    def excludes_zero(self) -> bool:
        """True when the interval excludes 0: the effect is more than seed-to-seed noise at this level."""
        return excludes_zero(self.low, self.high)


def _resampled_statistic(curves: np.ndarray, statistic: str, window: float, ddof: int,
                         index: np.ndarray) -> np.ndarray:
    """``statistic`` of ``curves`` [seeds, checkpoints] for each row of seed indices ``index`` [B, seeds]."""
    head = curves[:, :window_length(curves.shape[1], window)][index]  # [B, seeds, window]
    if statistic == "mean_seed_std":
        values = mean_seed_std(head, ddof)
    elif statistic == "std_of_auc":
        values = head.sum(axis=2).std(axis=1, ddof=ddof)
    else:
        raise DataError(f"unknown stability statistic {statistic!r}; choose one of {', '.join(STABILITY_STATISTICS)}")
    scale = max(1.0, float(np.abs(head).max(initial=0.0))) * head.shape[2]
    return np.where(values < 1e-9 * scale, 0.0, values)  # identical seeds: float residue of the mean is 0


def change_interval(ours: np.ndarray, reference: np.ndarray, statistic: str, window: float = 0.7, ddof: int = 0,
                    samples: int = 2000, seed: int = 0, confidence: float = 0.95) -> Interval:
    """Is ours' change in a Table 2 std metric against ``reference`` more than noise? (section 4.4)

    ``statistic`` is ``mean_seed_std`` or ``std_of_auc`` of ``stability``. Each of ``samples`` resamples draws,
    independently within each method, as many seeds as it has with replacement; the interval is the percentile
    interval at ``confidence`` of the relative changes 100 (ours - ref) / |ref|. Resamples where the reference's
    statistic is 0 (all its drawn seeds alike) are ``left_out``. Fewer than 2 seeds: NaN interval. With 3 seeds a
    method has only 10 distinct resamples, so the interval is coarse.
    """
    a, b = as_curves(ours), as_curves(reference)
    observed = relative_change(getattr(stability(a, window, ddof), statistic),
                               getattr(stability(b, window, ddof), statistic))
    if min(a.shape[0], b.shape[0]) < 2:
        return Interval(observed, math.nan, math.nan, 0)
    rng = np.random.default_rng(seed)
    stat_a = _resampled_statistic(a, statistic, window, ddof, rng.integers(0, a.shape[0], (samples, a.shape[0])))
    stat_b = _resampled_statistic(b, statistic, window, ddof, rng.integers(0, b.shape[0], (samples, b.shape[0])))
    defined = stat_b > 0
    if not defined.any():
        return Interval(observed, math.nan, math.nan, samples, samples)
    low, high = percentile_interval(100.0 * (stat_a[defined] - stat_b[defined]) / stat_b[defined], confidence)
    return Interval(observed, float(low), float(high), samples, int(samples - defined.sum()))


def saturated(curves: dict[str, np.ndarray], threshold: float = 95.0, early: float = 0.25) -> bool:
    """A task is saturated when every method's seed-mean success reaches ``threshold`` % within the first
    ``early`` fraction of checkpoints (the paper omits such tasks from Table 2: variance is uninformative)."""
    if not curves:
        return False
    for success in curves.values():
        mean = as_curves(success).mean(axis=0)
        n = max(int(np.ceil(early * mean.size)), 1)
        if mean[:n].max() < threshold:
            return False
    return True
