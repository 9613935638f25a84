"""The online estimator with a robust (M-estimation) range update: the common practice of
down-weighting NLOS-biased ranges instead of learning their bias.

Reference method: the M-estimation Kalman update as an iteratively reweighted least-squares
(IRLS) problem — Zhao, Panerati & Schoellig, "Learning-based bias correction for time difference
of arrival ultra-wideband localization of resource-constrained mobile robots", IEEE RA-L 6(2),
2021 (the robust TWR/TDoA update of the Crazyflie firmware, which uses the Geman–McClure cost) —
with the Geman–McClure function of Geman & McClure (1987). Written from the published method;
only the measurement term is robustified here (the prior term stays quadratic), and no code is
taken from the firmware.

The MAP range update with a robust measurement term is

    x⁺ = argmin ½‖x − x⁻‖²_{P⁻¹} + c² ρ(r(x)/(c·s)),   r(x) = z − h(x),

with s = √P_y the standard deviation of the innovation that the unscented transform predicts,
P_y = H P⁻ Hᵀ + σ²_b + σ² (the state's spread of the sigma points' ranges, the bias profile's
variance σ²_b if ``bias`` is set, and σ² = σ_uwb², ``config.uwb_std`` m), and the
Geman–McClure function of a normalised residual u = e/c, e = r/s:

    ρ(u) = (u²/2)/(1 + u²),   ψ(u) = ρ'(u) = u/(1 + u²)²,   w(u) = ψ(u)/u = 1/(1 + u²)².

In e the cost is c²ρ(e/c) with derivative c·ψ(e/c) = w(e/c)·e: the IRLS weight of the squared
residual e² is w(e/c) (w = 1 for e → 0, w ≈ (c/e)⁴ for |e| ≫ c: redescending, so a gross
outlier has almost no influence). Each IRLS step is a Kalman update from the same prior with
the measurement variance inflated to σ²/w; the weight is re-evaluated from the residual at the
current iterate:

    x₀ = x⁻;  for j = 0 … iterations − 1:  w_j = w(r(x_j)/(c·s)),  x_{j+1} = UKF(x⁻, P⁻; σ²/w_j).

Why s and not σ_uwb: a residual is judged against what the filter expects it to be. With an
uncertain state (after the start, after a stretch of rejected ranges, with a learned variance
profile) a range several σ_uwb from the prediction can be entirely consistent, and judging it
against σ_uwb alone rejects exactly the ranges that would correct the state; with s it is kept.
For a well-converged filter H P Hᵀ ≪ σ², so P_y ≈ σ² and the rule is the σ_uwb rule. The same
s, the prior's, normalises every iterate's residual: it is the uncertainty of the prediction
the residual is measured against, and it does not depend on w (the reweighted innovation
variance P_y − σ² + σ²/w would grow as w falls and make the weight a function of itself).

The UKF statistics (ȳ, P_xy, P_y − σ²) do not depend on the noise, so the unscented transform
(``uwb_ibe.onboard.estimator.unscented_range_update``, 2n sigma points (3-5)–(3-9)) runs once and every
reweighted update is a scalar rescaling: with S_w = P_y − σ² + σ²/w and g = P_y/S_w,
dx_w = g·dx, P_w = P⁻ − g(P⁻ − P⁺). The bias profile's variance σ²_b stays un-weighted inside
P_y; only Σuwb is inflated. r(x_j) uses h at the iterate's mean position,
‖p_a − p_j‖ + b̄(η(p_j)).

Recovery: a redescending update cannot pull back an estimate that is already wrong by many s —
the ranges then look like outliers, get w ≈ 0 and the state is never corrected (nor, with a
small process noise, does P grow fast enough to re-admit them). Not every range is rejected,
though: an anchor whose line of sight is perpendicular to the error measures almost the same
distance to the estimate as to the truth and still agrees (its update moves the state along its
own line of sight, not back). The estimator therefore keeps, for the last ``recovery_window``
weighted updates, whether each one's final weight was below ``recovery_weight`` (a rejection;
``rejected_in_window`` counts them); when the window is full and at least ``recovery_share`` of
it are rejections, the recovery is triggered: ``recoveries`` goes up by one, the window is
emptied, and the next ``recovery_updates`` range updates are applied un-weighted (w = 1, the
plain UKF update of ``OnlineEstimator``, exactly; ``plain_left`` counts those still to come).
The un-weighted updates are not entered into the window, so the next trigger needs a full
window of weighted updates again. One NLOS anchor among good ones (one in 7 rejected) is far
below the share and never triggers it. ``recovery_window=None`` disables the recovery;
``recovery_share=1`` with ``recovery_updates=1`` is the rule "after ``recovery_window``
consecutive rejections, one un-weighted update" (the window is emptied at every trigger, so a
full window of rejections is a run of that many in a row).

Defaults: ``scale`` c = 3.0 (in units of s, so 0.15 m for a converged filter with
σ_uwb = 0.05 m, more while the state is uncertain). For Gaussian noise the M-estimator keeps
≈ 91 % asymptotic efficiency (c = 2: 78 %, c = 3.79: 95 %; (E ψ')²/E ψ² under N(0, 1)); these
figures are for e ~ N(0, 1), which is what the innovation normalised by s is for a consistent
filter, and for a well-converged one s ≈ σ_uwb, so they are the figures of the σ_uwb rule. An
innovation of 6 s (0.3 m for s = 0.05 m, a typical NLOS error in the thesis's appendix A) gets
w = 1/(1 + 4)² = 0.04, of 10 s w ≈ 0.007; 2 s keeps w ≈ 0.48. ``iterations`` = 3 (the firmware
uses 2). Started from the prior, the iterates approach the IRLS fixed point from the
down-weighted side (w_j grows, the more the larger H P Hᵀ/σ² is, since the update then removes
more of the residual): with H P Hᵀ = σ² (P_y = 2σ²) a 1 s residual gets w 0.81, 0.94, 0.94 and
a correction within 3 % of the plain UKF's (0.5 s: 0.7 %), a 3 s residual w 0.25, 0.37, 0.43
(fixed point ≈ 0.47), so 3 iterations stay conservative; for a converged filter (H P Hᵀ ≪ σ²)
the residual barely changes between iterates and w ≈ w(e/c) of the first (1 s: 0.81, 3 s:
0.26). A gross outlier (20 s) keeps w < 1e-3 from the first iteration.

The recovery's defaults were chosen by flying the realistic setups (A-real, B-real, seeds 0–2,
30 laps each; sim/README.md has the table). ``recovery_weight`` = 0.1 (w < 0.1 is e > 1.47c ≈
4.4 s: a range the update practically ignores). ``recovery_window`` = 40 updates: about six
rounds of setups A/B's 7 anchors (0.2 s at 200 Hz, 0.6 s at A-real's 70 Hz), and fewer than
the 45 of 50 far ranges at which the vehicle runner declares the flight lost, so a recovery is
tried before that check can end the flight. ``recovery_share`` = 0.75: the rule of 40
*consecutive* rejections (share 1, one un-weighted update) lost the vehicle in 4 of those 6
runs, since the anchors that still agree with a lost estimate break every run of rejections;
with 75 % (30 of 40) and one round all 6 flew 30 laps (with 100 % and one round 4 of 6 were
still lost); in a flight that is not lost the rejected share is mostly lower (0.38–0.53 of all
ranges on A-real and B-real, where a recovery triggers 9–120 times in 30 laps; 0.05 on setup
A, where it never triggers). ``recovery_updates`` = None, i.e. one per anchor: one round of the
anchors, so the plain updates see every line of sight (one un-weighted update per trigger, with
the 75 % share, still lost 2 of 6 runs). The price is that a triggered recovery also
applies NLOS-biased ranges un-weighted, so on the realistic setups the robust update is worse
than the plain estimator (``base``; MAE ξ over laps 10–30 +19 … +48 % on A-real, +62 … +115 %
on B-real), while on setup A it stays better (about half of ``base``'s).
"""
from __future__ import annotations

import collections
import math

import numpy as np

from uwb_ibe.onboard.estimator import EstimatorConfig, OnlineEstimator, difference_bias, unscented_range_update
from uwb_ibe.protocol.ranging import TWR

__all__ = ["RobustEstimator", "geman_mcclure_rho", "geman_mcclure_psi", "geman_mcclure_weight",
           "make_robust", "RECOVERY_WINDOW", "RECOVERY_SHARE", "RECOVERY_UPDATES", "RECOVERY_WEIGHT"]

RECOVERY_WINDOW = 40    # weighted updates over which the share of rejections is taken
RECOVERY_SHARE = 0.75   # share of rejections in a full window that triggers a recovery
RECOVERY_UPDATES = None  # un-weighted updates per recovery; None: one per anchor (one round)
RECOVERY_WEIGHT = 0.1   # a final weight below this counts as a rejection


def geman_mcclure_rho(e, scale: float = 1.0):
    """Scaled Geman–McClure cost c²ρ(e/c) = ½e²/(1 + (e/c)²) of normalised residuals e (any
    shape, dimensionless); scale c > 0 in the units of e."""
    e = np.asarray(e, dtype=np.float64)
    return 0.5 * e * e / (1.0 + (e / scale) ** 2)


def geman_mcclure_psi(e, scale: float = 1.0):
    """Influence d/de [c²ρ(e/c)] = e/(1 + (e/c)²)² = w(e/c)·e."""
    e = np.asarray(e, dtype=np.float64)
    return e / (1.0 + (e / scale) ** 2) ** 2


def geman_mcclure_weight(e, scale: float = 1.0):
    """IRLS weight w(e/c) = 1/(1 + (e/c)²)², in (0, 1]."""
    e = np.asarray(e, dtype=np.float64)
    return 1.0 / (1.0 + (e / scale) ** 2) ** 2


class RobustEstimator(OnlineEstimator):
    """OnlineEstimator (section 3-1) with an IRLS Geman–McClure range update (see module doc).

    Extra parameters: ``scale`` c (units of the innovation std s = √P_y, default 3.0),
    ``iterations`` (IRLS steps, default 3, >= 1); the recovery: ``recovery_window`` (weighted
    updates looked back over, default ``RECOVERY_WINDOW`` = 40; None: no recovery),
    ``recovery_share`` (share of rejections in a full window that triggers it, in (0, 1],
    default ``RECOVERY_SHARE`` = 0.75), ``recovery_updates`` (un-weighted updates per trigger,
    >= 1, default ``RECOVERY_UPDATES`` = None: the number of anchors, one round),
    ``recovery_weight`` (a final weight below it is a rejection, in (0, 1], default
    ``RECOVERY_WEIGHT`` = 0.1); the module doc gives the reasons for each default. Prediction
    and barometer update are the parent's. After each ``update_range``: ``last_weight`` (final
    w; 1 for an un-weighted update), ``last_innovation`` (z − ȳ of the prior, m),
    ``last_innovation_std`` (s, m); ``rejected_in_window`` (rejections among the window's
    updates), ``plain_left`` (un-weighted updates still to come) and ``recoveries`` (triggers
    so far).
    """

    def __init__(self, path, anchor_positions, config: EstimatorConfig | None = None,
                 position=None, velocity=None, attitude=None, eta: float | None = None, *,
                 scale: float = 3.0, iterations: int = 3,
                 recovery_window: int | None = RECOVERY_WINDOW,
                 recovery_share: float = RECOVERY_SHARE,
                 recovery_updates: int | None = RECOVERY_UPDATES,
                 recovery_weight: float = RECOVERY_WEIGHT):
        super().__init__(path, anchor_positions, config, position, velocity, attitude, eta)
        if not (math.isfinite(scale) and scale > 0.0):
            raise ValueError(f"scale must be finite and > 0 (units of the innovation std), got {scale!r}")
        if int(iterations) < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations!r}")
        if recovery_window is not None and int(recovery_window) < 1:
            raise ValueError(f"recovery_window must be >= 1 or None (no recovery), got {recovery_window!r}")
        if not (math.isfinite(recovery_share) and 0.0 < recovery_share <= 1.0):
            raise ValueError(f"recovery_share must be in (0, 1], got {recovery_share!r}")
        if recovery_updates is not None and int(recovery_updates) < 1:
            raise ValueError(f"recovery_updates must be >= 1 or None (one per anchor), got {recovery_updates!r}")
        if not (math.isfinite(recovery_weight) and 0.0 < recovery_weight <= 1.0):
            raise ValueError(f"recovery_weight must be in (0, 1], got {recovery_weight!r}")
        self.scale = float(scale)
        self.iterations = int(iterations)
        self.recovery_window = None if recovery_window is None else int(recovery_window)
        self.recovery_share = float(recovery_share)
        self.recovery_updates = len(self.anchors) if recovery_updates is None else int(recovery_updates)
        self.recovery_weight = float(recovery_weight)
        # rejections in a full window that trigger: ⌈share·window⌉ (the rounding guards 0.7·40 = 28.000…04)
        self._trigger_count = (None if self.recovery_window is None
                               else max(1, math.ceil(round(self.recovery_share * self.recovery_window, 9))))
        self._window = collections.deque(maxlen=self.recovery_window or 1)  # True: rejected
        self.rejected_in_window = 0
        self.plain_left = 0
        self.recoveries = 0
        self.last_weight = 1.0
        self.last_innovation = math.nan
        self.last_innovation_std = math.nan

    def _bias_at(self, anchor: int, reference: int = TWR):
        """(b̄, σ²) of the measurement of ``anchor`` (a TDOA difference: less ``reference``'s, the
        variances summed; ``difference_bias``) at sigma-point positions (k, 3) → ((k,), (k,)), or None."""
        bias = self.bias
        if bias is None:
            return None
        def bias_at(pts):
            eta = self.path.path_variable_near(pts, self.eta, 0.5)
            return difference_bias(bias, anchor, reference, eta)

        return bias_at

    def _predicted_range(self, anchor: int, p, reference: int = TWR) -> float:
        """h at one position p (3,): ‖p_a − p‖ + b̄(η(p)) (b̄ only with ``bias``); for a TDOA range
        difference less ‖p_A − p‖ + b̄_A(η(p)) of the reference anchor A."""
        d = self.anchors[anchor] - p
        y = math.sqrt(float(d @ d))
        if reference >= 0:
            d = self.anchors[reference] - p
            y -= math.sqrt(float(d @ d))
        if self.bias is not None:
            eta = self.path.track(p, self.eta)[0]
            y += float(self.bias.mean(anchor, eta)[0])
            if reference >= 0:
                y -= float(self.bias.mean(reference, eta)[0])
        return y

    def update_range(self, anchor: int, z: float, reference: int = TWR) -> float:
        """Robust range update with z (m) of anchor index ``anchor`` (a TDOA range difference:
        less the distance to ``reference``); returns z − ȳ (m)."""
        a = int(anchor)
        ref = int(reference)
        z = float(z)
        var = self._uwb_var
        p0 = self.p
        dx, P_post, innovation, P_y = unscented_range_update(
            p0, self.P, self.anchors[a], z, var, self._bias_at(a, ref), None if ref < 0 else self.anchors[ref])
        S = P_y - var  # state (and bias-variance) part of the innovation variance
        if (self.plain_left == 0 and self._trigger_count is not None
                and len(self._window) == self.recovery_window
                and self.rejected_in_window >= self._trigger_count):
            # at least recovery_share of the last recovery_window were rejected: a recovery
            self.recoveries += 1
            self.plain_left = self.recovery_updates
            self._window.clear()
            self.rejected_in_window = 0
        if self.plain_left > 0:
            # un-weighted: the plain UKF update of OnlineEstimator.update_range, bit for bit
            self.plain_left -= 1
            self.P = P_post
            self._apply(dx)
            w = 1.0
        else:
            inv_cs = 1.0 / (self.scale * math.sqrt(P_y))  # 1/(c·√P_y), the prior's P_y throughout
            g = 0.0  # x₀ = prior
            w = 1.0
            for _ in range(self.iterations):
                u = (z - self._predicted_range(a, p0 + g * dx[:3], ref)) * inv_cs
                w = 1.0 / (1.0 + u * u) ** 2
                g = P_y * w / (S * w + var)  # = P_y/S_w, safe for w → 0
            if self._trigger_count is not None:
                rejected = w < self.recovery_weight
                if len(self._window) == self.recovery_window:
                    self.rejected_in_window -= self._window[0]
                self._window.append(rejected)
                self.rejected_in_window += rejected
            self.P = self.P - g * (self.P - P_post)
            self._apply(g * dx)
        self.last_weight = w
        self.last_innovation = innovation
        self.last_innovation_std = math.sqrt(P_y)
        return innovation


def make_robust(path, anchors, config: EstimatorConfig | None = None, position=None,
                **overrides) -> RobustEstimator:
    """A RobustEstimator with the module's defaults (c = 3 innovation stds, 3 iterations; a
    recovery of one round of un-weighted updates when 75 % of the last 40 were rejected);
    ``overrides`` go to the constructor."""
    return RobustEstimator(path, anchors, config, position=position, **overrides)
