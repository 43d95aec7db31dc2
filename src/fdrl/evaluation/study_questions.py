"""The answers to a study's questions (``[[study.questions]]`` of ``fdrl.study_arms``), from its curves alone.

Each question asks whether one arm differs from others, per task, in the two things Table 2 and Fig. 4 are
about, each with a two-sided permutation test (``statistics.permutation_test``: calibrated at any seed count,
with the smallest p-value the design can reach) and a bootstrap interval (``statistics.bootstrap_*``):

- stability: the mean seed std over the stability window (section 4.4), tested on the log ratio;
- performance: each seed's normalised area under its whole success curve (mean success over all checkpoints),
  tested on the difference of the arms' means;

and, across tasks, rliable's IQM of the per-seed AUCs and its performance profile (Agarwal et al. 2021).

The verdict rule, fixed in the study config before any run: a difference is claimed when p <= alpha (the
direction is the sign of the observed statistic); otherwise "no difference detected", with the smallest p the
design can reach beside it, so that "cannot answer" (min p > alpha) is not mistaken for "no difference".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fdrl.evaluation.metrics import Interval, aggregate_across_tasks, mean_seed_std
from fdrl.evaluation.results import Curves
from fdrl.evaluation.statistics import (
    AUC_DIFFERENCE,
    LOG_STD_RATIO,
    PermutationTest,
    Profile,
    bootstrap_auc_difference,
    bootstrap_log_std_ratio,
    performance_profile,
    permutation_test,
    seed_auc,
    window_head,
)
from fdrl.study_arms import Question, Study

PROFILE_TAUS = (25.0, 50.0, 75.0, 90.0)
"""Thresholds (% success, per-seed AUC) of the performance profile table."""


@dataclass(frozen=True)
class Answer:
    """One question's answer on one task, for one pair of arms."""

    task: str
    arm: str
    against: str
    seeds: tuple[int, int]
    final: tuple[float, float]
    mean_seed_std: tuple[float, float]
    std_change: Interval
    std_test: PermutationTest
    auc: tuple[float, float]
    auc_change: Interval
    auc_test: PermutationTest


def _aligned(a: Curves, b: Curves) -> tuple[np.ndarray, np.ndarray]:
    """Both arms' success at the checkpoints both reached."""
    common = np.intersect1d(a.steps, b.steps)
    return a.success[:, np.isin(a.steps, common)], b.success[:, np.isin(b.steps, common)]


def answer(task: str, arm: str, against: str, a: Curves, b: Curves, window: float, ddof: int, alpha: float,
           permutations: int, bootstrap: int, seed: int) -> Answer:
    """The tests and intervals of ``a`` against ``b`` on ``task`` (module docstring)."""
    sa, sb = _aligned(a, b)
    std = (float(mean_seed_std(window_head(sa, window), ddof)), float(mean_seed_std(window_head(sb, window), ddof)))
    return Answer(
        task, arm, against, (sa.shape[0], sb.shape[0]), (float(sa[:, -1].mean()), float(sb[:, -1].mean())), std,
        bootstrap_log_std_ratio(sa, sb, window, ddof, samples=bootstrap, seed=seed),
        permutation_test(sa, sb, LOG_STD_RATIO, window, ddof, samples=permutations, seed=seed),
        (float(seed_auc(sa).mean()), float(seed_auc(sb).mean())),
        bootstrap_auc_difference(sa, sb, samples=bootstrap, seed=seed),
        permutation_test(sa, sb, AUC_DIFFERENCE, 1.0, ddof, samples=permutations, seed=seed))


def verdict(test: PermutationTest, alpha: float, lower: str, higher: str) -> str:
    """The rule of the module docstring, in words."""
    if test.p_value <= alpha:
        return lower if test.observed < 0 else higher
    if test.min_p_value > alpha:
        return f"cannot answer at {alpha:g} (smallest reachable p {test.min_p_value:.2g})"
    return "no difference detected"


def _p(test: PermutationTest) -> str:
    kind = "exact" if test.exact else f"{test.samples:,} permutations"
    return f"{test.p_value:.3g} ({kind}; min {test.min_p_value:.2g})"


def _ci(interval: Interval, digits: int = 0) -> str:
    if math.isnan(interval.low):
        return f"{interval.estimate:+.{digits}f} [–]"
    unit = "%" if interval.unit == "%" else ""
    return (f"{interval.estimate:+.{digits}f}{unit} [{interval.low:+.{digits}f}, {interval.high:+.{digits}f}]")


ANSWER_HEADER = ["Task", "Arm / against", "Seeds", "Final success (%)", "Mean seed std", "Δ mean seed std [95% CI]",
                 "p (log std ratio)", "Stability", "AUC (%)", "Δ AUC, points [95% CI]", "p (AUC)", "Performance"]


def answer_row(x: Answer, alpha: float) -> list[str]:
    return [x.task, f"`{x.arm}` / `{x.against}`", f"{x.seeds[0]} / {x.seeds[1]}",
            f"{x.final[0]:.1f} / {x.final[1]:.1f}", f"{x.mean_seed_std[0]:.2f} / {x.mean_seed_std[1]:.2f}",
            _ci(x.std_change), _p(x.std_test), verdict(x.std_test, alpha, "more stable", "less stable"),
            f"{x.auc[0]:.1f} / {x.auc[1]:.1f}", _ci(x.auc_change, 1), _p(x.auc_test),
            verdict(x.auc_test, alpha, "worse", "better")]


def auc_scores(curves: dict[tuple[str, str], Curves], arms: list[str], tasks: list[str]) -> dict[str, np.ndarray]:
    """Per arm, the per-seed AUCs [seeds, tasks] on the tasks every listed arm has (seeds: as many as all share)."""
    common = [t for t in tasks if all((a, t) in curves for a in arms)]
    if not common:
        return {}
    runs = min(curves[(a, t)].success.shape[0] for a in arms for t in common)
    return {a: np.stack([seed_auc(curves[(a, t)].success[:runs]) for t in common], axis=1) for a in arms}


def interval_cell(value: float, low: float, high: float) -> str:
    """``value [low, high]`` at one decimal: an IQM or mean of AUC with its bootstrap interval."""
    return f"{value:.1f} [{low:.1f}, {high:.1f}]"


def profile_cells(profile: Profile) -> list[str]:
    """A performance profile's fraction above each threshold with its band, one cell per threshold."""
    return [f"{f:.2f} [{lo:.2f}, {hi:.2f}]" for f, lo, hi in zip(profile.fraction, profile.low, profile.high,
                                                                  strict=True)]


def aggregate_rows(curves: dict[tuple[str, str], Curves], arms: list[str], tasks: list[str], reps: int,
                   seed: int) -> tuple[list[str], list[list[str]]]:
    """IQM of per-seed AUC across tasks and the performance profile at ``PROFILE_TAUS``, one row per arm."""
    scores = auc_scores(curves, arms, tasks)
    header = ["Arm", "Runs x tasks", "IQM of AUC [95% CI]", *(f"P(AUC > {t:g})" for t in PROFILE_TAUS)]
    if not scores:
        return header, []
    iqm = aggregate_across_tasks(scores, reps=reps, seed=seed)
    profile = performance_profile(scores, PROFILE_TAUS, reps=reps, seed=seed)
    body = []
    for arm in arms:
        i, p = iqm[arm], profile[arm]
        body.append([f"`{arm}`", f"{i.runs} x {i.tasks}", interval_cell(i.iqm, i.iqm_low, i.iqm_high),
                     *profile_cells(p)])
    return header, body


def question_answers(study: Study, question: Question, curves: dict[tuple[str, str], Curves], tasks: list[str],
                     window: float, ddof: int, bootstrap: int, seed: int) -> list[Answer]:
    """Every (task, against) answer of ``question`` whose two arms both have results."""
    out = []
    for task in tasks:
        for other in question.against:
            if (question.arm, task) in curves and (other, task) in curves:
                out.append(answer(task, question.arm, other, curves[(question.arm, task)], curves[(other, task)],
                                  window, ddof, study.alpha, study.permutations, bootstrap, seed))
    return out
