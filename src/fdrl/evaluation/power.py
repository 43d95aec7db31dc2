"""Power of the stability test by simulation from measured per-seed curves (issue 29).

What change in Table 2's mean seed std (section 4.4: the std across seeds of the success rate at each checkpoint
of the first 70% of the curve, averaged over them) can a study with n seeds per arm and E evaluation episodes
per checkpoint detect, with ``statistics.permutation_test`` on the log std ratio at level alpha?

The model of one arm, from one measured (method, task) of a committed study (``results.csv`` per seed):

1. each measured seed's success curve over the window, as a probability, smoothed by a 3-checkpoint moving
   average (the measured curves hold the study's own evaluation noise, 10 episodes in the 3-seed study; the
   average removes most of it and little of the seed-to-seed differences, which last many checkpoints);
2. a simulated seed's success probability is ``clip(m + r * x, 0, 1)`` with m the smoothed seeds' mean curve
   and x a draw from the Gaussian with their sample covariance across checkpoints (rank seeds - 1), so the
   simulated seeds vary as the measured ones did, in shape as well as size; ``r`` scales that variation
   (r = 1: the measured arm; r = 0.4: a method with 60% less seed-to-seed variation, before clipping);
3. the evaluation: each checkpoint's success rate is Binomial(E, p) / E, at the episode count being planned.

The reference arm has r = 1, the other arm r; the effect is stated as the change in the *expected mean seed std*
that r produces at that n and E (clipping and evaluation noise included), estimated from the same simulations,
so it reads in Table 2's units. Power is the fraction of simulated studies whose test rejects at alpha.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fdrl.errors import DataError
from fdrl.evaluation.statistics import LOG_STD_RATIO, STD_FLOOR, permutation_test, window_head


@dataclass(frozen=True)
class SeedModel:
    """The measured arm a simulation draws seeds from: its mean probability curve and seed variation."""

    label: str
    mean: np.ndarray
    """[W] smoothed seed-mean success probability over the window."""
    deviations: np.ndarray
    """[k, W] smoothed seeds minus ``mean``."""
    measured_mean_seed_std: float
    """the measured (unsmoothed) mean seed std, in percent."""


def _smooth(curves: np.ndarray, width: int) -> np.ndarray:
    if width <= 1:
        return curves
    pad = width // 2
    padded = np.pad(curves, ((0, 0), (pad, width - 1 - pad)), mode="edge")
    kernel = np.ones(width) / width
    return np.stack([np.convolve(row, kernel, mode="valid") for row in padded])


def seed_model(success: np.ndarray, label: str, window: float = 0.7, smooth: int = 3, ddof: int = 0) -> SeedModel:
    """The model of the measured arm ``success`` [seeds, checkpoints] in percent (at least 2 seeds)."""
    head = window_head(np.asarray(success, dtype=np.float64), window)
    if head.shape[0] < 2:
        raise DataError(f"{label}: a seed model needs at least 2 measured seeds, got {head.shape[0]}")
    smoothed = _smooth(head / 100.0, smooth)
    mean = smoothed.mean(axis=0)
    return SeedModel(label, mean, smoothed - mean, float(head.std(axis=0, ddof=ddof).mean()))


def simulate_arm(model: SeedModel, scale: float, seeds: int, episodes: int, rng: np.random.Generator
                 ) -> np.ndarray:
    """``seeds`` simulated success curves [seeds, W] in percent: the model's seeds scaled by ``scale`` and
    evaluated with ``episodes`` episodes per checkpoint (module docstring)."""
    k = model.deviations.shape[0]
    g = rng.standard_normal((seeds, k))
    variation = g @ model.deviations / np.sqrt(k - 1)
    p = np.clip(model.mean + scale * variation, 0.0, 1.0)
    return 100.0 * rng.binomial(episodes, p) / episodes


@dataclass(frozen=True)
class PowerPoint:
    """Power of one design against one effect."""

    scale: float
    change: float
    """the change in expected mean seed std (%) that ``scale`` gives (clipping, evaluation noise included)."""
    power: float
    simulations: int


def power_at(model: SeedModel, scale: float, seeds: int, episodes: int, alpha: float = 0.05,
             simulations: int = 200, permutations: int = 499, seed: int = 0, ddof: int = 0) -> PowerPoint:
    """Simulate ``simulations`` studies of two arms of ``seeds`` seeds (the reference, r = 1, and r = ``scale``),
    test each with the two-sided permutation test on the log std ratio (``permutations`` Monte Carlo splits, or
    exact where there are few), and count rejections at ``alpha``."""
    rng = np.random.default_rng(seed)
    rejected, std_ref, std_arm = 0, 0.0, 0.0
    for i in range(simulations):
        ref = simulate_arm(model, 1.0, seeds, episodes, rng)
        arm = simulate_arm(model, scale, seeds, episodes, rng)
        std_ref += ref.std(axis=0, ddof=ddof).mean()
        std_arm += arm.std(axis=0, ddof=ddof).mean()
        test = permutation_test(arm, ref, LOG_STD_RATIO, window=1.0, ddof=ddof, std_floor=STD_FLOOR,
                                samples=permutations, seed=seed * 100_003 + i)
        rejected += test.rejects(alpha)
    change = 100.0 * (std_arm / std_ref - 1.0) if std_ref > 0 else float("nan")
    return PowerPoint(scale, float(change), rejected / simulations, simulations)


DECREASES = (0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1)
INCREASES = (1.25, 1.5, 2.0, 2.5, 3.0, 4.0)


def detectable_change(points: Sequence[PowerPoint], target: float = 0.8) -> float:
    """The smallest |change| with power >= ``target`` along ``points`` (ordered by growing effect), linearly
    interpolated between the last point below and the first at or above it; NaN when none reaches it."""
    previous = None
    for point in points:
        if point.power >= target:
            if previous is None or previous.power >= target:
                return point.change
            w = (target - previous.power) / (point.power - previous.power)
            return previous.change + w * (point.change - previous.change)
        previous = point
    return float("nan")


def power_curve(model: SeedModel, scales: Sequence[float], seeds: int, episodes: int, alpha: float = 0.05,
                simulations: int = 200, permutations: int = 499, seed: int = 0, stop_at: float = 0.95
                ) -> list[PowerPoint]:
    """``power_at`` along ``scales`` (ordered by growing effect), stopping once power reaches ``stop_at``."""
    points = []
    for j, scale in enumerate(scales):
        points.append(power_at(model, scale, seeds, episodes, alpha, simulations, permutations, seed + j))
        if points[-1].power >= stop_at:
            break
    return points


def power_at_change(points: Sequence[PowerPoint], change: float) -> float:
    """Power at the effect ``change`` (%), linearly interpolated along ``points``; NaN outside their range."""
    changes = np.array([p.change for p in points])
    powers = np.array([p.power for p in points])
    order = np.argsort(changes)
    changes, powers = changes[order], powers[order]
    if not (changes[0] <= change <= changes[-1]):
        return float("nan")
    return float(np.interp(change, changes, powers))
