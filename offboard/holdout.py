"""Does a new θ help? The held-out check of a lap's update (an addition to the thesis).

Learning must not make the vehicle's estimate worse where that can be detected. Before a lap's
range errors B(j) (2-5) update the RLS filters for good, a share of them is held out: the ranges
of every k-th 1 s block of the lap (contiguous blocks, because neighbouring ranges share their
NLOS error and the MAP's local error). A candidate θ is fitted on the rest, and both it and the
θ the vehicle flies with now are scored on the held-out ranges by the squared prediction error
of the mean profile the vehicle subtracts from a range, (e − b̄(η))² (b̄ = 0 for a vehicle with no
θ yet). The update is refused when the candidate's mean score is larger than the current θ's by
more than two standard errors of the paired per-range differences — a difference the lap's data
can detect, not noise.

Only the mean is checked, so frameworks whose vehicle applies only the variance (``ribe-var``)
are not. A likelihood check of the variance would refuse RIBE's first laps: the RLS starts the
variance at the conservative prior θ̄_σ² = 0.15² m² with the weight of one lap's ranges (5-1-1),
so after one lap a line-of-sight range is given several times σ_uwb², which a likelihood scores
as worse than no θ although the flights gain from it.

What it cannot detect: the errors come from the lap's MAP trajectory, so a MAP that is wrong as
a whole (shifted, with the shift in the offsets) produces held-out errors that agree with the
rest. That is what ``uwb_ibe.offboard.frameworks.map_plausibility`` checks.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["HoldoutVerdict", "holdout_mask", "prediction_error", "compare_on_holdout", "BLOCK_SECONDS"]

#: length of a held-out block, s
BLOCK_SECONDS = 1.0


def holdout_mask(range_time, share: float, block: float = BLOCK_SECONDS) -> np.ndarray:
    """(M,) bool: the ranges in every k-th block of ``block`` s, k = round(1/share), counted
    from the lap's first range (the middle block of each group of k). share 0 → all False."""
    t = np.asarray(range_time, dtype=np.float64)
    if share <= 0 or t.size == 0:
        return np.zeros(t.size, bool)
    k = max(2, int(round(1.0 / share)))
    index = np.floor((t - t.min()) / block).astype(np.int64)
    return index % k == k // 2


def prediction_error(profiles, anchor, eta, error, reference=None) -> np.ndarray:
    """(e − b̄(η))² per range (M,) m²: profiles a uwb_ibe.protocol.bias.BiasProfiles or None (no θ:
    b̄ = 0), anchor (M,) int, eta (M,) m, error (M,) m; reference (M,) or None: a TDOA row's b̄ is
    b̄_B − b̄_A (``uwb_ibe.protocol.ranging``)."""
    error = np.asarray(error, dtype=np.float64)
    if profiles is None:
        return error * error
    m = profiles.parametrization.evaluate_at(eta, profiles.theta_mean[np.asarray(anchor)])
    if reference is not None and np.any(np.asarray(reference) >= 0):
        tdoa = np.asarray(reference) >= 0
        m = m - np.where(tdoa, profiles.parametrization.evaluate_at(
            eta, profiles.theta_mean[np.where(tdoa, reference, 0)]), 0.0)
    return (error - m) ** 2


@dataclass
class HoldoutVerdict:
    """score_new, score_current: mean (e − b̄)² on the held-out ranges, m²; standard_error of
    their paired difference; n held-out ranges; worse: the candidate is worse by more than two
    standard errors."""

    score_new: float
    score_current: float
    standard_error: float
    n: int

    @property
    def worse(self) -> bool:
        return self.score_new - self.score_current > 2.0 * self.standard_error

    @property
    def verdict(self) -> str:
        d = self.score_new - self.score_current
        if self.worse:
            return "worse"
        return "better" if d < -2.0 * self.standard_error else "no detectable change"

    def diagnostics(self) -> dict:
        return {"holdout_n": self.n, "holdout_rms_new": float(np.sqrt(self.score_new)),
                "holdout_rms_current": float(np.sqrt(self.score_current)),
                "holdout_score_se": self.standard_error, "holdout_verdict": self.verdict}


def compare_on_holdout(new, current, anchor, eta, error, reference=None) -> HoldoutVerdict:
    """Score ``new`` against ``current`` (BiasProfiles or None) on held-out errors (arrays (M,);
    reference: TDOA rows' reference anchors, or None)."""
    score_new = prediction_error(new, anchor, eta, error, reference)
    score_current = prediction_error(current, anchor, eta, error, reference)
    n = int(score_new.size)
    se = float(np.std(score_new - score_current, ddof=1) / np.sqrt(n)) if n > 1 else float("inf")
    return HoldoutVerdict(float(np.mean(score_new)), float(np.mean(score_current)), se, n)
