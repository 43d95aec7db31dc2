"""Plain verdicts on the numbers of ``fdrl.diagnose.metrics``, each with the threshold behind it.

A verdict is healthy (``ok`` True), not (False) or not applicable (None: e.g. the centralized baseline has no
clients to compare). Thresholds are named constants; each docstring says why that value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

SCALE_BAND = (0.5, 2.0)
SPREAD_MIN = 0.1
COLLAPSE_STD = 0.1
TRIVIAL_RATIO = 1.0
CHANCE_TOLERANCE = 1e-4
ACTIVE_FRACTION = 0.8
TIE_FRACTION_MAX = 0.01
SHARED_DISTANCE = 1e-2
UNIFORM_FRACTION = 0.95

THRESHOLDS = {
    "SCALE_BAND": "E‖z‖ / E‖s‖ outside 0.5-2x: TD3's first layer reads [s, z(s), z(s, a)] and the larger part "
                  "dominates its pre-activations (issue 28's target for the inputs; SALE's AvgL1Norm fixes z's scale "
                  "for this reason).",
    "SPREAD_MIN": "z's within-task RMS spread sqrt(Σ var_j) below 10% of the norm of its mean: TD3 reads mostly one "
                  "constant offset and the state sits in a small relative variation "
                  "(docs/experiments/embedding-scale-2026-12-21.md: per-dimension stds of 2-15 on norms of 10²-10³).",
    "COLLAPSE_STD": "mean per-dimension std below 0.1: eq 5's hinge pushes each dimension's std up to γ = 1; a tenth "
                    "of it means the variance term lost to the priors and z is collapsing.",
    "TRIVIAL_RATIO": "F_phi's held-out MSE at or above the trivial predictor z(s') ~ z(s)'s: it predicts the next "
                     "latent no better than not moving.",
    "CHANCE_TOLERANCE": "a wrong-action loss within 1e-4 of its chance value is inactive: near chance eq 7 is "
                        "ln 2 − margin / (2T), so 1e-4 at T = 0.1 is a mean cosine margin below 2e-5, float32's "
                        "resolution for latents of norm 10²-10³.",
    "ACTIVE_FRACTION": "a wrong-action loss below 0.8 x its chance value acts (issue 28's target at the last round); "
                       "between that and chance − tolerance it is weak.",
    "TIE_FRACTION_MAX": "more than 1% of held-out rows with the true and wrong action's cosines exactly equal in "
                        "float32: the cosines are at float32's resolution, eq 7 has no gradient on those rows (and "
                        "the rounds' accuracy counts a tie as a miss).",
    "SHARED_DISTANCE": "clients' encoders within 1% of their norm of the seed's mean encoder: one shared encoder in "
                       "effect, without the task-specific structure eq 14 exists to retain.",
    "UNIFORM_FRACTION": "effective clients 1/Σw² at or above 95% of N at every round: the similarity weights are "
                        "uniform in effect and eq 9-13 reduce to FedAvg (with uniform_mix 0.5 and N = 7 the most "
                        "selective weights give 2.8).",
}
"""Why each threshold has its value (written into diagnose.md beside the values)."""


@dataclass(frozen=True)
class Verdict:
    """One check of one (method, seed, client) or (method, seed): healthy or not, in words, with its threshold."""

    check: str
    ok: bool | None
    text: str
    threshold: str

    @property
    def status(self) -> str:
        return {True: "ok", False: "unhealthy", None: "n/a"}[self.ok]


def _x(value: float) -> str:
    return f"{value:.3g}x"


def scale_verdict(z_scale: float, z_sa_scale: float) -> Verdict:
    """Input scale of z(s) and z(s, a) against the state's (``SCALE_BAND``)."""
    low, high = SCALE_BAND
    threshold = f"E‖z‖ / E‖s‖ within {low:g}-{high:g}x"
    outside = [name for name, v in (("z(s)", z_scale), ("z(s, a)", z_sa_scale)) if not low <= v <= high]
    text = f"z(s) {_x(z_scale)}, z(s, a) {_x(z_sa_scale)} the state's norm"
    if not outside:
        return Verdict("input scale", True, f"on the state's scale: {text}", threshold)
    side = "above" if max(z_scale, z_sa_scale) > high else "below"
    return Verdict("input scale", False, f"{' and '.join(outside)} {side} the band: {text}", threshold)


def spread_verdict(z_std: float, z_spread: float) -> Verdict:
    """Within-task variation of z(s) (``COLLAPSE_STD``, ``SPREAD_MIN``)."""
    threshold = f"per-dim std ≥ {COLLAPSE_STD:g}, spread ≥ {SPREAD_MIN:.0%} of ‖mean z‖"
    if z_std < COLLAPSE_STD:
        return Verdict("within-task spread", False, f"collapsing: per-dim std {z_std:.3g}", threshold)
    if z_spread < SPREAD_MIN:
        return Verdict("within-task spread", False, f"mostly a constant offset: spread {z_spread:.1%} of ‖mean z‖ "
                       f"(per-dim std {z_std:.3g})", threshold)
    return Verdict("within-task spread", True, f"varies: spread {z_spread:.1%} of ‖mean z‖, per-dim std "
                   f"{z_std:.3g}", threshold)


def dynamics_verdict(mse_ratio: float) -> Verdict:
    """F_phi against the trivial predictor (``TRIVIAL_RATIO``)."""
    threshold = f"held-out MSE ratio < {TRIVIAL_RATIO:g}"
    if mse_ratio < TRIVIAL_RATIO:
        return Verdict("F_phi vs trivial", True, f"F_phi beats z(s') ~ z(s): MSE ratio {mse_ratio:.3g}", threshold)
    return Verdict("F_phi vs trivial", False, f"F_phi worse than z(s') ~ z(s): MSE ratio {mse_ratio:.3g}", threshold)


def chance_name(form: str, count: int) -> str:
    """How the chance value reads: ln 2 (eq 7) or ln(K + 1) (InfoNCE over K wrong actions)."""
    return "ln 2" if form == "paper" else f"ln {count + 1}"


def tolerance_text(value: float) -> str:
    """1e-4 as "1e-4" (not 0.0001)."""
    return f"{value:.0e}".replace("e-0", "e-")


def wrong_action_verdict(loss: float, chance: float, chance_label: str, since: int | None,
                         last_round: int | None, train_last: float = math.nan, term: str = "eq 7") -> Verdict:
    """The held-out wrong-action loss (``term``: eq 7, or its InfoNCE form) against its chance value
    (``CHANCE_TOLERANCE``, ``ACTIVE_FRACTION``); ``since``: the round from which the rounds' (train) loss stayed at
    chance, if it did; ``train_last``: that loss at the last round ``last_round``."""
    threshold = (f"inactive: |loss − {chance_label}| ≤ {tolerance_text(CHANCE_TOLERANCE)}; "
                 f"acts: < {ACTIVE_FRACTION:g} x {chance_label}")
    logged = (f" since round {since}" if since is not None else
              f" (rounds' train loss {train_last:.4g} at round {last_round})"
              if last_round is not None and not math.isnan(train_last) else "")
    if abs(loss - chance) <= CHANCE_TOLERANCE:
        return Verdict("wrong-action loss", False, f"{term} inactive: loss = {chance_label} ± "
                       f"{tolerance_text(CHANCE_TOLERANCE)}{logged}", threshold)
    ratio = loss / chance
    if loss > chance:
        return Verdict("wrong-action loss", False, f"{term} above chance: loss {loss:.4g} = {ratio:.3f} x "
                       f"{chance_label}{logged}", threshold)
    if ratio < ACTIVE_FRACTION:
        return Verdict("wrong-action loss", True, f"{term} acts: loss {loss:.4g} = {ratio:.2f} x {chance_label}",
                       threshold)
    return Verdict("wrong-action loss", False, f"{term} weak: loss {loss:.4g} = {ratio:.3f} x {chance_label}{logged}",
                   threshold)


def ties_verdict(ties: float, accuracy: float) -> Verdict:
    """Exact float32 ties of the wrong-action cosines (``TIE_FRACTION_MAX``), and the untied accuracy beside."""
    threshold = f"ties ≤ {TIE_FRACTION_MAX:.0%} of rows"
    acc = "no untied rows" if math.isnan(accuracy) else f"untied accuracy {accuracy:.2f}"
    if ties <= TIE_FRACTION_MAX:
        return Verdict("wrong-action ties", True, f"resolved: {ties:.1%} ties, {acc}", threshold)
    return Verdict("wrong-action ties", False, f"cosines at float32 resolution: {ties:.1%} ties, {acc}", threshold)


def encoders_verdict(method: str, clients: int, identical_clients: int, max_relative_distance: float,
                     global_mix: float) -> Verdict:
    """How different one seed's clients' exported encoders are (``SHARED_DISTANCE``); the centralized baseline
    has one pooled encoder by design."""
    threshold = f"personalised: relative distance ≥ {SHARED_DISTANCE:g} to the seed's mean encoder"
    if method == "centralized" or clients < 2:
        return Verdict("client encoders", None, "one pooled encoder for every task (by design)", threshold)
    if identical_clients == clients:
        return Verdict("client encoders", False, f"all {clients} clients' encoders byte-identical: no personalisation"
                       f" (federation.global_mix = {global_mix:g})", threshold)
    if max_relative_distance < SHARED_DISTANCE:
        return Verdict("client encoders", False, f"near-identical: at most {max_relative_distance:.2e} of the norm "
                       f"apart (federation.global_mix = {global_mix:g})", threshold)
    return Verdict("client encoders", True, f"personalised: up to {max_relative_distance:.3g} of the norm apart",
                   threshold)


def weights_verdict(method: str, clients: int, effective_last: float, effective_min: float) -> Verdict:
    """Effective clients per round from the round logs' weights (``UNIFORM_FRACTION``)."""
    threshold = f"selective: effective clients < {UNIFORM_FRACTION:.0%} of N at some round"
    numbers = f"effective clients {effective_last:.2f} of {clients} at the last round, min {effective_min:.2f}"
    if method == "centralized" or clients < 2:
        return Verdict("effective clients", None, "one client: no aggregation", threshold)
    if math.isnan(effective_min):
        return Verdict("effective clients", None, "no weights logged", threshold)
    if effective_min >= UNIFORM_FRACTION * clients:
        design = " (FedAvg by design)" if method == "fedavg" else " (eq 9-13 act as FedAvg)"
        return Verdict("effective clients", None if method == "fedavg" else False,
                       f"uniform in effect{design}: {numbers}", threshold)
    return Verdict("effective clients", True, f"selective: {numbers}", threshold)
