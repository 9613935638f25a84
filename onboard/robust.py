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

    x⁺ = argmin ½‖x − x⁻‖²_{P⁻¹} + c² ρ(r(x)/(cσ)),   r(x) = z − h(x),

with σ = σ_uwb (``config.uwb_noise``, m) and the Geman–McClure function of a normalised
residual u = e/c, e = r/σ:

    ρ(u) = (u²/2)/(1 + u²),   ψ(u) = ρ'(u) = u/(1 + u²)²,   w(u) = ψ(u)/u = 1/(1 + u²)².

In e the cost is c²ρ(e/c) with derivative c·ψ(e/c) = w(e/c)·e: the IRLS weight of the squared
residual e² is w(e/c) (w = 1 for e → 0, w ≈ (c/e)⁴ for |e| ≫ c: redescending, so a gross
outlier has almost no influence). Each IRLS step is a Kalman update from the same prior with
the measurement variance inflated to σ²/w; the weight is re-evaluated from the residual at the
current iterate:

    x₀ = x⁻;  for j = 0 … iterations − 1:  w_j = w(r(x_j)/(cσ)),  x_{j+1} = UKF(x⁻, P⁻; σ²/w_j).

The UKF statistics (ȳ, P_xy, P_y − σ²) do not depend on the noise, so the unscented transform
(``onboard.estimator.unscented_range_update``, 2n sigma points (3-5)–(3-9)) runs once and every
reweighted update is a scalar rescaling: with S_w = P_y − σ² + σ²/w and g = P_y/S_w,
dx_w = g·dx, P_w = P⁻ − g(P⁻ − P⁺). The bias profile's variance σ²(η), if ``bias`` is set, stays
un-weighted inside P_y; only Σuwb is inflated. r(x_j) uses h at the iterate's mean position,
‖p_a − p_j‖ + b̄(η(p_j)).

Defaults: ``scale`` c = 3.0 (in units of σ_uwb, so 0.15 m for σ_uwb = 0.05 m): for Gaussian
LOS noise the M-estimator keeps ≈ 91 % asymptotic efficiency (c = 2: 78 %, c = 3.79: 95 %;
(E ψ')²/E ψ² under N(0, 1)), while a range biased by 0.3 m (6σ, a typical NLOS error in the
thesis's appendix A) gets w = 1/(1 + 4)² = 0.04 and by 0.5 m w ≈ 0.007; a 0.1 m residual keeps
w ≈ 0.52. ``iterations`` = 3 (the firmware uses 2). Started from the prior, the iterates
approach the IRLS fixed point from the down-weighted side (w_j grows): for a 1σ residual the
final w ≈ 0.94–0.97 and the correction is within 3.5 % of the plain UKF's (0.5σ: 0.8 %); for a
3σ residual w goes 0.25, 0.37, 0.43 (fixed point ≈ 0.47), so 3 iterations stay conservative;
a gross outlier (20σ) keeps w < 1e-3 from the first iteration.
"""
from __future__ import annotations

import math

import numpy as np

from onboard.estimator import EstimatorConfig, OnlineEstimator, unscented_range_update

__all__ = ["RobustEstimator", "geman_mcclure_rho", "geman_mcclure_psi", "geman_mcclure_weight",
           "make_robust"]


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

    Extra parameters: ``scale`` c (units of σ_uwb, default 3.0), ``iterations`` (IRLS steps,
    default 3, >= 1). Prediction and barometer update are the parent's. After each
    ``update_range``: ``last_weight`` (final w), ``last_innovation`` (z − ȳ of the prior, m).
    """

    def __init__(self, path, anchor_positions, config: EstimatorConfig | None = None,
                 position=None, velocity=None, attitude=None, eta: float | None = None, *,
                 scale: float = 3.0, iterations: int = 3):
        super().__init__(path, anchor_positions, config, position, velocity, attitude, eta)
        if not (math.isfinite(scale) and scale > 0.0):
            raise ValueError(f"scale must be finite and > 0 (units of sigma_uwb), got {scale!r}")
        if int(iterations) < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations!r}")
        self.scale = float(scale)
        self.iterations = int(iterations)
        self._res_scale = self.scale * self.config.uwb_noise  # cσ, m
        self.last_weight = 1.0
        self.last_innovation = math.nan

    def _bias_at(self, anchor: int):
        """(b̄, σ²) of ``anchor`` at sigma-point positions (k, 3) → ((k,), (k,)), or None."""
        bias = self.bias
        if bias is None:
            return None
        def bias_at(pts):
            eta = self.path.closest(pts, eta_guess=self.eta, window=0.5).eta
            return bias.mean_and_variance(anchor, eta)

        return bias_at

    def _predicted_range(self, anchor: int, p) -> float:
        """h at one position p (3,): ‖p_a − p‖ + b̄(η(p)) (b̄ only with ``bias``)."""
        d = self.anchors[anchor] - p
        y = math.sqrt(float(d @ d))
        if self.bias is not None:
            eta = self.path.track(p, self.eta)[0]
            y += float(self.bias.mean(anchor, eta)[0])
        return y

    def update_range(self, anchor: int, z: float) -> float:
        """Robust range update with z (m) of anchor index ``anchor``; returns z − ȳ (m)."""
        a = int(anchor)
        z = float(z)
        var = self._uwb_var
        p0 = self.p
        dx, P_post, innovation, P_y = unscented_range_update(
            p0, self.P, self.anchors[a], z, var, self._bias_at(a))
        S = P_y - var  # state (and bias-variance) part of the innovation variance
        inv_cs = 1.0 / self._res_scale
        g = 0.0  # x₀ = prior
        w = 1.0
        for _ in range(self.iterations):
            u = (z - self._predicted_range(a, p0 + g * dx[:3])) * inv_cs
            w = 1.0 / (1.0 + u * u) ** 2
            g = P_y * w / (S * w + var)  # = P_y/S_w, safe for w → 0
        self.P = self.P - g * (self.P - P_post)
        self._apply(g * dx)
        self.last_weight = w
        self.last_innovation = innovation
        return innovation


def make_robust(path, anchors, config: EstimatorConfig | None = None, position=None,
                **overrides) -> RobustEstimator:
    """A RobustEstimator with the module's defaults (c = 3σ_uwb, 3 iterations); ``overrides``
    go to the constructor."""
    return RobustEstimator(path, anchors, config, position=position, **overrides)
