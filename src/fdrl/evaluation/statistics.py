"""Tests and intervals that can answer either way at a study's seed count (issue 29), pure numpy/scipy.

Table 2's stability claim (section 4.4) is about the *mean seed std* (``metrics.stability``), its performance
claims about success, summarised per seed by the area under its success curve (``seed_auc``). Here: two-sided
``permutation_test``s of two arms' seeds (calibrated at any seed count; each states the smallest p-value its
design can reach), percentile-bootstrap intervals over seeds (``bootstrap_log_std_ratio``,
``bootstrap_auc_difference``) and rliable's ``performance_profile`` (Agarwal et al. 2021). Success rates are in
percent; curves are arrays ``[seeds, checkpoints]`` (why, at 3 seeds: ``docs/study.md``).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fdrl.errors import DataError
from fdrl.evaluation.metrics import (
    Interval,
    as_curves,
    mean_seed_std,
    percentile_interval,
    seeded_global_rng,
    window_length,
)

LOG_STD_RATIO = "log_std_ratio"
"""log(mean seed std of A) - log(mean seed std of B), each floored at ``std_floor``: 0 = equally stable."""
AUC_DIFFERENCE = "auc_difference"
"""mean over A's seeds of each seed's AUC minus B's: 0 = equal performance (AUC in %, ``seed_auc``)."""
STATISTICS = (LOG_STD_RATIO, AUC_DIFFERENCE)

STD_FLOOR = 0.5
"""Floor (percentage points) on a mean seed std before its logarithm. Ten evaluation episodes resolve success in
steps of 10 points and 100 episodes in steps of 1, so a seed std below half a point means "the seeds agree at
every checkpoint" (e.g. none of them ever succeeds) at any episode count a study uses; without the floor such an
arm has log std = -inf and every ratio against it is +-inf, so nothing about its size could be read."""

EXACT_LIMIT = 20_000
"""Enumerate every split of the pooled seeds up to this many (5 + 5 seeds: 252); Monte Carlo above (10 + 10:
184,756)."""


def _pair(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a, b = as_curves(a, "arm A"), as_curves(b, "arm B")
    if a.shape[1] != b.shape[1]:
        raise DataError(f"the two arms have {a.shape[1]} and {b.shape[1]} checkpoints; compare curves evaluated at "
                        "the same steps")
    return a, b


def window_head(curves: np.ndarray, window: float) -> np.ndarray:
    """The first ``window`` fraction of the checkpoints (``metrics.window_length``: 28 of 40 at 0.7)."""
    return curves[..., :window_length(curves.shape[-1], window)]


def seed_auc(curves: np.ndarray, window: float = 1.0) -> np.ndarray:
    """Each seed's normalised area under its success curve over the first ``window`` of the checkpoints: the mean
    success over those checkpoints (%), i.e. the area in units of the window's length (0-100)."""
    return window_head(as_curves(curves, "the arm"), window).mean(axis=-1)


def _statistic(name: str, a: np.ndarray, b: np.ndarray, ddof: int, std_floor: float) -> np.ndarray:
    """``name`` for windowed groups ``a`` [..., n_a, W] and ``b`` [..., n_b, W] (batched over leading axes)."""
    if name == LOG_STD_RATIO:
        return (np.log(np.maximum(mean_seed_std(a, ddof), std_floor))
                - np.log(np.maximum(mean_seed_std(b, ddof), std_floor)))
    if name == AUC_DIFFERENCE:
        return a.mean(axis=(-2, -1)) - b.mean(axis=(-2, -1))
    raise DataError(f"unknown test statistic {name!r}; choose one of {', '.join(STATISTICS)}")


def statistic(name: str, a: np.ndarray, b: np.ndarray, window: float = 0.7, ddof: int = 0,
              std_floor: float = STD_FLOOR) -> float:
    """The test statistic ``name`` (``LOG_STD_RATIO`` or ``AUC_DIFFERENCE``) of arm ``a`` against arm ``b`` over the
    first ``window`` of their checkpoints."""
    a, b = _pair(a, b)
    return float(_statistic(name, window_head(a, window), window_head(b, window), ddof, std_floor))


@dataclass(frozen=True)
class PermutationTest:
    """A two-sided permutation test of arm A against arm B."""

    statistic: str
    observed: float
    """the statistic of the observed split (A's seeds against B's)."""
    p_value: float
    min_p_value: float
    """the smallest p-value this design can give, whatever the data (exact: 2 / splits for equal arms, whose
    complement split gives -observed; 1 / splits otherwise; Monte Carlo: 1 / (samples + 1))."""
    splits: int
    """distinct splits of the pooled seeds into the two arms' sizes, C(n_a + n_b, n_a)."""
    samples: int
    """splits evaluated (= splits when exact)."""
    exact: bool
    seeds: tuple[int, int]

    def rejects(self, alpha: float = 0.05) -> bool:
        return bool(self.p_value <= alpha)


def smallest_p_value(n_a: int, n_b: int, samples: int = 9_999, exact_limit: int = EXACT_LIMIT) -> float:
    """The smallest two-sided p-value ``permutation_test`` can return for arms of ``n_a`` and ``n_b`` seeds."""
    splits = math.comb(n_a + n_b, n_a)
    if splits <= exact_limit:
        return (2 if n_a == n_b else 1) / splits
    return 1 / (samples + 1)


def _split_indices(n_a: int, n_b: int, exact: bool, samples: int, rng: np.random.Generator) -> np.ndarray:
    """Rows of pooled-seed indices, the first ``n_a`` of each row forming arm A: every split (exact; the observed
    split first) or ``samples`` uniformly random ones."""
    n = n_a + n_b
    if exact:
        rows = []
        for chosen in itertools.combinations(range(n), n_a):
            rest = [i for i in range(n) if i not in chosen]
            rows.append([*chosen, *rest])
        return np.array(rows, dtype=np.int64)
    return np.argsort(rng.random((samples, n)), axis=1)


def permutation_test(a: np.ndarray, b: np.ndarray, statistic: str = LOG_STD_RATIO, window: float = 0.7,
                     ddof: int = 0, std_floor: float = STD_FLOOR, samples: int = 9_999,
                     exact_limit: int = EXACT_LIMIT, seed: int = 0) -> PermutationTest:
    """Two-sided permutation test of H0 "A's and B's seeds are exchangeable" with ``statistic`` over the first
    ``window`` of the checkpoints of ``a`` [n_a, checkpoints] and ``b`` [n_b, checkpoints].

    The seeds of both arms are pooled; every way of splitting them into groups of n_a and n_b (exact, when
    C(n_a + n_b, n_a) <= ``exact_limit``) or ``samples`` random ways (Monte Carlo, ``seed``) give the statistic's
    null distribution. p = the fraction of splits whose |statistic| is at least the observed one (Monte Carlo:
    (1 + hits) / (1 + samples), which counts the observed split, so that P(p <= alpha) <= alpha holds exactly).
    Both statistics are antisymmetric (swapping the arms negates them), so |.| makes the test two-sided.
    A float tolerance of 1e-9 relative counts ties as hits (ties come from repeated success values).
    """
    a, b = _pair(a, b)
    if statistic not in STATISTICS:
        raise DataError(f"unknown test statistic {statistic!r}; choose one of {', '.join(STATISTICS)}")
    n_a, n_b = a.shape[0], b.shape[0]
    pooled = window_head(np.concatenate([a, b]), window)
    observed = float(_statistic(statistic, pooled[:n_a], pooled[n_a:], ddof, std_floor))
    splits = math.comb(n_a + n_b, n_a)
    exact = splits <= exact_limit
    index = _split_indices(n_a, n_b, exact, samples, np.random.default_rng(seed))
    values = np.concatenate([_statistic(statistic, pooled[part[:, :n_a]], pooled[part[:, n_a:]], ddof, std_floor)
                             for part in np.array_split(index, max(1, len(index) // 4096))])
    hits = int(np.sum(np.abs(values) >= abs(observed) * (1 - 1e-9) - 1e-12))
    p = hits / len(index) if exact else (1 + hits) / (1 + len(index))
    return PermutationTest(statistic, observed, float(min(p, 1.0)),
                           smallest_p_value(n_a, n_b, samples, exact_limit), splits, len(index), exact, (n_a, n_b))


def _resample(n: int, samples: int, rng: np.random.Generator, distinct: int) -> tuple[np.ndarray, int]:
    """``samples`` resamples of ``n`` seeds with replacement, each holding at least ``distinct`` different seeds
    (the others are redrawn until they do); returns them and how many draws were redrawn."""
    index = rng.integers(0, n, (samples, n))
    redrawn = 0
    for _ in range(1000):
        bad = np.array([len(set(row)) < distinct for row in index.tolist()])
        if not bad.any():
            return index, redrawn
        redrawn += int(bad.sum())
        index[bad] = rng.integers(0, n, (int(bad.sum()), n))
    raise DataError(f"could not draw resamples of {n} seeds with {distinct} distinct ones")


def bootstrap_log_std_ratio(a: np.ndarray, b: np.ndarray, window: float = 0.7, ddof: int = 0,
                            std_floor: float = STD_FLOOR, samples: int = 4_000, seed: int = 0,
                            confidence: float = 0.95) -> Interval:
    """A percentile-bootstrap interval of A's change in mean seed std against B's, in percent:
    100 (exp(log ratio) - 1), from the interval of the floored log ratio (``LOG_STD_RATIO``).

    Not pinned at -100% as a naive bootstrap is at 3 seeds (a resample repeating one seed has std 0, probability
    n / n^n): resamples with fewer than two distinct seeds in an arm are redrawn (the observed arms show spread),
    the stds are floored at ``std_floor`` on the log scale (an arm whose seeds agree everywhere gives a finite bound
    at the evaluation's resolution), and the resampling's low bias in std, the same factor in both arms at equal
    seed counts, cancels in the ratio. It still reaches near -100% when the data say so. Fewer than 2 seeds: NaN.
    """
    a, b = _pair(a, b)
    ha, hb = window_head(a, window), window_head(b, window)
    estimate = float(_statistic(LOG_STD_RATIO, ha, hb, ddof, std_floor))
    if min(a.shape[0], b.shape[0]) < 2:
        return Interval(100 * math.expm1(estimate), math.nan, math.nan, 0)
    rng = np.random.default_rng(seed)
    ia, ra = _resample(a.shape[0], samples, rng, 2)
    ib, rb = _resample(b.shape[0], samples, rng, 2)
    low, high = percentile_interval(_statistic(LOG_STD_RATIO, ha[ia], hb[ib], ddof, std_floor), confidence)
    return Interval(100 * math.expm1(estimate), 100 * math.expm1(low), 100 * math.expm1(high), samples, ra + rb)


def bootstrap_auc_difference(a: np.ndarray, b: np.ndarray, window: float = 1.0, samples: int = 4_000,
                             seed: int = 0, confidence: float = 0.95) -> Interval:
    """A percentile-bootstrap interval of the difference of mean per-seed AUCs (``seed_auc``, percentage points),
    seeds resampled within each arm. Means of resamples are never degenerate, so nothing is redrawn."""
    a, b = _pair(a, b)
    auc_a, auc_b = seed_auc(a, window), seed_auc(b, window)
    estimate = float(auc_a.mean() - auc_b.mean())
    if min(a.shape[0], b.shape[0]) < 2:
        return Interval(estimate, math.nan, math.nan, 0, unit="points")
    rng = np.random.default_rng(seed)
    ia, ib = rng.integers(0, len(auc_a), (samples, len(auc_a))), rng.integers(0, len(auc_b), (samples, len(auc_b)))
    low, high = percentile_interval(auc_a[ia].mean(axis=1) - auc_b[ib].mean(axis=1), confidence)
    return Interval(estimate, float(low), float(high), samples, unit="points")


@dataclass(frozen=True)
class Profile:
    """rliable's performance profile of one arm: the fraction of (run, task) scores above each threshold."""

    taus: np.ndarray
    fraction: np.ndarray
    low: np.ndarray
    high: np.ndarray


def performance_profile(scores: dict[str, np.ndarray], taus: Sequence[float], reps: int = 2000, seed: int = 0,
                        confidence: float = 0.95) -> dict[str, Profile]:
    """Score distributions (Agarwal et al. 2021, rliable): for each arm, ``scores[arm]`` [runs, tasks], the mean
    over tasks of the fraction of runs scoring above each of ``taus``, with stratified-bootstrap bands (runs
    resampled within tasks; ``seeded_global_rng``)."""
    from rliable import library

    clean = {m: np.asarray(s, dtype=np.float64) for m, s in scores.items() if np.asarray(s).size}
    tau = np.asarray(list(taus), dtype=np.float64)
    with seeded_global_rng(seed):
        fractions, bands = library.create_performance_profile(clean, tau, reps=reps,
                                                              confidence_interval_size=confidence)
    return {m: Profile(tau, np.asarray(fractions[m]), np.asarray(bands[m][0]), np.asarray(bands[m][1]))
            for m in clean}
