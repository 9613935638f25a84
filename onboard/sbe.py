"""The Sequential Bias Estimator (SBE) of chapter 4: the online estimator with the state
augmented by the mean-bias parameters of every anchor, (4-1)–(4-5).

Augmented state x̃ = (x, θ_b̄) with x = (p, v, R(δ)) of section 3-1 (``uwb_ibe.onboard.estimator``) and
θ_b̄ = (θ_1, …, θ_A), θ_a ∈ R^{N_b} the truncated-Fourier coefficients (2-12)/(2-13) of anchor a's
mean bias b̄_a(η) = h(η)ᵀθ_a along the closed path (m). The covariance P̃ (n, n), n = 9 + A·N_b,
is over (δp, δv, δ, θ_1, …, θ_A) — the attribute ``P`` of this class is that full P̃.

* ``predict`` (4-1): OnlineEstimator's EKF prediction (3-2) for the first nine error states, and
  the random walk θ̇ = ν_bias for the bias parameters. F̃ = diag(F, I), Q̃ = diag(Q, Σbias), so
  only the 9×9 block and the 9×(A·N_b) cross block change: P̃_xx ← F P_xx Fᵀ + Q (the parent's
  code), P̃_xθ ← F P̃_xθ, P̃_θθ ← P̃_θθ + Σbias. **Σbias is a variance per prediction step** (one
  estimator step, 5 ms at 200 Hz; the thesis's Q̃ = diag(Σacc, Σgyr, Σbias) is per step as its
  Σacc, Σgyr are per sample): with the thesis's (4e-6)² a parameter's standard deviation grows by
  4e-6·√3000 ≈ 0.2 mm per 15 s lap.
* ``update_baro`` (3-3): the parent's linear Kalman update, run on the full augmented state (the
  barometer row of H̃ is e_z over p and zero over θ, so the gain's θ rows come from P̃_θ,pz).
* ``update_range`` (4-2)–(4-5) and (3-9): an unscented update with the n + 1 simplex sigma points
  (filterpy.kalman.SimplexSigmaPoints: Moireau & Chapelle's simplex, weights 1/(n+1), the
  thesis's "spherical transformation ... n+1 sigma points" with its equal weights in (4-3)–(4-5)),
  model h = ‖p_a − p⁽ⁱ⁾‖ + b̄(η(p⁽ⁱ⁾), θ_a⁽ⁱ⁾) with η by the path's closest point (2-3)/(2-4), and
  P̃_y += Σuwb (0.08², 4-1-1). Optional Mahalanobis gating (appendix F-4, the thesis's [18]).

Fast but exact range update
---------------------------
h depends only on s = (p, θ_a), k = 3 + N_b of the n components. Write r for the others. For any
set of sigma points of the full state whose r-parts are an affine function of their s-parts plus
deviations uncorrelated (under the weights) with every function of s, the unscented moments are

    ȳ, P̃_y, P̃_sy  from the s-parts alone,    P̃_ry = P̃_rs P̃_ss⁻¹ P̃_sy,        (*)

i.e. P̃_xy = P̃_{:,s} P̃_ss⁻¹ P̃_sy: the exact linear-regression (Gaussian conditioning) form for
the components h does not depend on. So the update needs h at the k + 1 distinct s-points only
(and never the n + 1 full points), a k×k Cholesky and one k-vector triangular solve. Two sigma
sets are offered (``sigma_points``):

* ``"augmented"`` (default) — **the n + 1 simplex of the full augmented state, exactly**: with
  the square root taken as the upper-triangular S (P̃ = S Sᵀ) of the state ordered (r, s), the
  simplex matrix's rows are such that the first n − k + 1 of the n + 1 points share one s-part
  (weight (n − k + 1)/(n + 1) together) and their r-parts deviate from it in directions
  uncorrelated with y, so (*) holds exactly: the update equals the brute-force (4-3)–(4-5) over
  all n + 1 points (tests/test_sbe.py checks this with filterpy's SimplexSigmaPoints on all 87
  points). The k + 1 distinct s-points are s̄ + U z_j with U the upper-triangular factor of
  P̃_ss (U Uᵀ = P̃_ss) and z_j the last k coordinates of the unit simplex points n − k … n.
  (Any square root gives a valid n + 1 simplex; the thesis does not fix one. filterpy's default
  lower factor with the state in its natural order would put n − k points at s̄ and add spurious
  sample correlations between y and the r-directions, which this choice avoids.)
* ``"marginal"`` — the equal-weight k + 1 simplex of the marginal N(s̄, P̃_ss)
  (SimplexSigmaPoints(k)), s⁽ʲ⁾ = s̄ + U z_j, combined with (*). This equals the unscented update
  of the full state over the product set {(s⁽ʲ⁾, r̄ + P̃_rs P̃_ss⁻¹(s⁽ʲ⁾ − s̄) ± √(n−k) C e_i)}
  (C Cᵀ = P̃_r|s), a valid 2(n − k)(k + 1)-point sigma set of the full Gaussian whose s-marginal
  is the marginal simplex (also checked by brute force in the tests). Its points lie at ≈ √k σ
  instead of up to √n σ.

Performance: ``predict`` and ``update_range`` are compiled (numba: ``augmented_predict``,
``augmented_range_update`` in ``uwb_ibe.onboard.sbe_kernels``; the numpy code stays as
``_predict_reference`` and ``_update_range_reference``, which tests/test_sbe.py checks the kernels
against, step by step, and both against the brute force; they agree to rounding). Their speed is docs/benchmarks.md's
(``python -m benchmarks.closed_loop --frameworks sbe,sbe-3,sbe-const``).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
from filterpy.kalman import SimplexSigmaPoints
from scipy.linalg import blas, lapack

from uwb_ibe.onboard.estimator import EstimatorConfig, FilterArrays, OnlineEstimator, filter_work
from uwb_ibe.onboard.filter_kernels import predict_state
from uwb_ibe.onboard.sbe_kernels import augmented_predict, augmented_range_update
from uwb_ibe.protocol.bias import NO_BIAS_TABLES, BiasProfiles, Fourier
from uwb_ibe.protocol.path import PathTables

__all__ = ["SequentialBiasEstimator", "SBE_FRAMEWORKS", "make_sbe", "simplex_marginal_set"]

#: framework name → SequentialBiasEstimator keyword arguments (4-1-1, F-4; the registry entries are in protocol/frameworks.py)
SBE_FRAMEWORKS = {
    "sbe": {"n_basis": 11},
    "sbe-3": {"n_basis": 3},
    "sbe-const": {"n_basis": 1},
    "sbe-const-md": {"n_basis": 1, "mahalanobis_gate": 3.0},
}


def _unit_simplex(n: int) -> np.ndarray:
    """The n + 1 simplex points of N(0, I_n) from filterpy: (n, n + 1), column i = point i."""
    return SimplexSigmaPoints(n).sigma_points(np.zeros(n), np.eye(n)).T


def simplex_marginal_set(n: int, k: int, mode: str = "augmented"):
    """Distinct unit sigma points of the k-dimensional marginal and their weights.

    mode ``"augmented"``: the last k coordinates of the n + 1 unit simplex points of N(0, I_n)
    (filterpy's SimplexSigmaPoints, weights 1/(n+1)); points 0 … n − k coincide there, so they are
    merged into one of weight (n − k + 1)/(n + 1). mode ``"marginal"``: the k + 1 unit simplex
    points of N(0, I_k), weights 1/(k+1).

    Returns Z (k, k + 1) (column j = point j) and w (k + 1,), with Σ w_j z_j = 0 and
    Σ w_j z_j z_jᵀ = I_k (checked).
    """
    if not 1 <= k <= n:
        raise ValueError(f"need 1 <= k <= n, got k={k}, n={n}")
    if mode == "augmented":
        full = _unit_simplex(n)[n - k:]  # (k, n + 1)
        head = full[:, : n - k + 1]
        if not np.allclose(head, head[:, :1], rtol=0.0, atol=1e-12):
            raise AssertionError("simplex points 0..n-k do not share their last k coordinates")
        Z = full[:, n - k:].copy()
        w = np.full(k + 1, 1.0 / (n + 1))
        w[0] = (n - k + 1) / (n + 1)
    elif mode == "marginal":
        Z = _unit_simplex(k)
        w = np.full(k + 1, 1.0 / (k + 1))
    else:
        raise ValueError(f"sigma_points must be 'augmented' or 'marginal', got {mode!r}")
    if not (np.allclose(Z @ w, 0.0, atol=1e-12) and np.allclose((Z * w) @ Z.T, np.eye(k), atol=1e-10)):
        raise AssertionError("simplex set does not have zero mean and unit covariance")
    return Z, w


class SequentialBiasEstimator(OnlineEstimator):
    """EKF + simplex-UKF estimator of x̃ = (p, v, R(δ), θ_b̄), chapter 4 (4-1)–(4-5).

    Parameters
    ----------
    path : uwb_ibe.protocol.path.ReferencePath (η of sigma points, L for the Fourier series).
    anchor_positions : (A, 3) m.
    config : EstimatorConfig — IMU and barometer noise, P0 of (p, v, δ). Its ``uwb_std`` is NOT
        used: the SBE has its own Σuwb (``uwb_noise``), 0.08 m in the thesis (4-1-1). Nor is its
        gyro-bias state: the SBE augments the thesis's nine-state filter, as chapter 4 does.
    position, velocity, attitude, eta : initial estimate as OnlineEstimator.
    n_basis : N_b, odd (truncated Fourier series (2-12), N_b = 2C + 1); 11, 3 or 1 (constant).
    uwb_noise : √Σuwb, m (default 0.08).
    bias_process_std : √Σbias, m per √(prediction step) (default 4e-6; see module doc).
    initial_bias_std : √(P̃0 of θ), m (default 0.001); θ0 = 0.
    mahalanobis_gate : None (off) or g: reject a range whose innovation has squared Mahalanobis
        distance (z − ȳ)²/P̃_y > g², i.e. |z − ȳ| > g·√P̃_y (g = 3.0 for ``sbe-const-md``).
    sigma_points : ``"augmented"`` (the thesis's n + 1 simplex of the full state, exactly) or
        ``"marginal"`` (k + 1 simplex of N(s̄, P̃_ss)); see the module doc.
    eta_window : ±m searched around ``eta`` for the sigma points' η (ReferencePath.closest).

    State: ``p`` (3,) m, ``v`` (3,) m/s, ``R`` (3, 3), ``theta`` (A·N_b,) m (``theta_mean`` is its
    (A, N_b) view), ``P`` (n, n) = P̃, ``eta`` m, ``baro_offset`` m. The parent's ``bias``
    attribute (offboard profiles) is not used by this range model. After each ``update_range``:
    ``last_innovation`` (m), ``last_innovation_var`` (P̃_y, m²), ``last_rejected`` (bool);
    counters ``n_range_updates``, ``n_rejected``.
    """

    #: predict and update_range compiled (numba); False: their numpy code, the reference
    compiled = True

    def __init__(self, path, anchor_positions, config: EstimatorConfig | None = None,
                 position=None, velocity=None, attitude=None, eta: float | None = None, *,
                 n_basis: int = 11, uwb_noise: float = 0.08, bias_process_std: float = 4e-6,
                 initial_bias_std: float = 0.001, mahalanobis_gate: float | None = None,
                 sigma_points: str = "augmented", eta_window: float = 1.0):
        if config is not None and config.has_gyro_bias_state:  # chapter 4 augments the nine-state filter
            config = dataclasses.replace(config, gyro_bias_std=0.0, gyro_bias_walk=0.0)
        super().__init__(path, anchor_positions, config, position, velocity, attitude, eta)
        self.parametrization = Fourier(n_basis, path.length)
        nb = self.n_basis = self.parametrization.n_basis
        A = self.anchors.shape[0]
        n = self.n_states = 9 + A * nb
        k = 3 + nb
        for name, val in (("uwb_noise", uwb_noise), ("bias_process_std", bias_process_std),
                          ("initial_bias_std", initial_bias_std)):
            if not (math.isfinite(val) and val >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0 (m), got {val!r}")
        if uwb_noise <= 0.0:
            raise ValueError("uwb_noise must be > 0")
        if mahalanobis_gate is not None and not mahalanobis_gate > 0.0:
            raise ValueError(f"mahalanobis_gate must be None or > 0, got {mahalanobis_gate!r}")
        self.uwb_noise = float(uwb_noise)
        self.bias_process_std = float(bias_process_std)
        self.initial_bias_std = float(initial_bias_std)
        self.mahalanobis_gate = None if mahalanobis_gate is None else float(mahalanobis_gate)
        self.sigma_points = sigma_points
        self.eta_window = float(eta_window)
        self.theta = np.zeros(A * nb)
        P = np.zeros((n, n))
        P[:9, :9] = self.P
        ti = np.arange(9, n)
        P[ti, ti] = self.initial_bias_std ** 2
        self.P = P
        self._ti = ti
        self._Z, self._w = simplex_marginal_set(n, k, sigma_points)
        self._Zt = np.ascontiguousarray(self._Z.T)  # (k + 1, k)
        # flat indices of P̃_ss, s = (p, θ_a), for every anchor: (A, k, k)
        s_idx = np.array([np.r_[0:3, 9 + a * nb: 9 + (a + 1) * nb] for a in range(A)])
        self._ss_flat = s_idx[:, :, None] * n + s_idx[:, None, :]
        self._s_buf = np.empty(k)
        self._is_cos = np.ascontiguousarray(self.parametrization.is_cos, dtype=np.bool_)
        self._half = path.half_window(self.eta_window)
        #: (N_b, Zt, w, omega, is_cos): the sigma set and regressors as ``augmented_range_update`` takes them
        self._sigma_set = (nb, self._Zt, self._w, np.ascontiguousarray(self.parametrization.omega, dtype=np.float64),
                           self._is_cos)
        self.last_innovation = math.nan
        self.last_innovation_var = math.nan
        self.last_rejected = False
        self.n_range_updates = 0
        self.n_rejected = 0

    # -------------------------------------------------------------- views
    @property
    def theta_mean(self) -> np.ndarray:
        """θ_b̄ as (A, N_b), m — a view of the state (writing into it changes the estimate)."""
        return self.theta.reshape(self.anchors.shape[0], self.n_basis)

    def profiles(self) -> BiasProfiles:
        """The current estimate as uwb_ibe.protocol.bias.BiasProfiles: mean θ_b̄ (A, N_b) copy, variance
        parameters zero (the SBE assumes a constant range variance, chapter 4)."""
        tm = self.theta_mean.copy()
        return BiasProfiles(self.parametrization, tm, np.zeros_like(tm))

    # -------------------------------------------------------------- prediction (3-2), (4-1)
    def predict(self, acc, gyro, dt: float):
        """(3-2) + (4-1) over dt (s): acc (3,) m/s² mean specific force (body), gyro (3,) rad/s.

        The parent's prediction of (p, v, R) and P̃_xx (9, 9) (``predict_state``); F (its
        Jacobian of this step) then propagates the cross block, P̃_xθ ← F P̃_xθ, and P̃_θθ gains
        Σbias on its diagonal (``augmented_predict``, compiled; ``compiled = False``: the numpy
        code of ``_predict_reference``)."""
        if not self.compiled:
            return self._predict_reference(acc, gyro, dt)
        Pt = self.P
        p, v, R, Pxx = np.empty(3), np.empty(3), np.empty((3, 3)), np.empty((9, 9))
        predict_state(self.p, self.v, self.R, np.ascontiguousarray(Pt[:9, :9]), np.asarray(acc, dtype=np.float64),
                      np.asarray(gyro, dtype=np.float64), float(dt), self._process_noise(dt), self._F, p, v, R, Pxx)
        self.p, self.v, self.R = p, v, R
        augmented_predict(Pt, Pxx, self._F, self.bias_process_std ** 2)

    def _predict_reference(self, acc, gyro, dt: float):
        """``predict`` in numpy: the parent's ``predict`` on the 9 × 9 block, F P̃_xθ by BLAS."""
        Pt = self.P
        self.P = Pt[:9, :9]
        try:
            super().predict(acc, gyro, dt)
            Pxx = self.P
        finally:
            self.P = Pt
        Pt[:9, :9] = Pxx
        C = self._F @ Pt[:9, 9:]
        Pt[:9, 9:] = C
        Pt[9:, :9] = C.T
        q = self.bias_process_std ** 2
        if q:
            Pt[self._ti, self._ti] += q

    # -------------------------------------------------------------- state correction
    def _apply(self, dx):
        """x̃ ⊕ dx, dx (n,): the parent's (p, v, R) correction and θ += dx[9:]."""
        self._apply_nine(dx)
        self.theta += dx[9:]

    # -------------------------------------------------------------- compiled periods
    def compiled_arrays(self, dt: float, path_tables: PathTables) -> FilterArrays:
        """The SBE as the compiled filter periods take it (``FilterArrays`` with sbe set): copies
        of (p, v, R, P̃) and its scalars (``load_compiled_arrays`` takes them back), θ its own
        array (updated in place, as ``_apply`` does), its constants and sigma set."""
        nb, Zt, w, omega, is_cos = self._sigma_set
        return FilterArrays(self.p.copy(), self.v.copy(), self.R.copy(), self.P.copy(), self.theta,
                            np.array([self.eta, self.baro_offset, self.last_innovation, self.last_innovation_var]),
                            np.array([self.n_range_updates, self.n_rejected, int(self.last_rejected)], dtype=np.int64),
                            self._process_noise(dt), self._F, np.ascontiguousarray(self.anchors, dtype=np.float64),
                            np.array([self.uwb_noise ** 2, self._baro_var,
                                      0.0 if self.mahalanobis_gate is None else self.mahalanobis_gate,
                                      self.bias_process_std ** 2]), True, True, NO_BIAS_TABLES, nb, self._half, Zt, w,
                            omega, is_cos, path_tables, filter_work(self.n_states))

    def load_compiled_arrays(self, arrays: FilterArrays) -> None:
        """Take back the state of ``compiled_arrays`` after the compiled periods."""
        self.p, self.v, self.R, self.P = arrays.p, arrays.v, arrays.R, arrays.P
        self.eta = float(arrays.f[0])
        self.last_innovation, self.last_innovation_var = float(arrays.f[2]), float(arrays.f[3])
        self.n_range_updates, self.n_rejected = int(arrays.i[0]), int(arrays.i[1])
        self.last_rejected = bool(arrays.i[2])

    # -------------------------------------------------------------- range (4-2)–(4-5), (3-9)
    def _sigma_eta(self, pos) -> np.ndarray:
        """η (m,) of sigma-point positions pos (m, 3) m: closest point (2-3)/(2-4) within
        ±``eta_window`` of ``eta``."""
        return self.path.path_variable_near(pos, self.eta, self.eta_window)

    def update_range(self, anchor: int, z: float) -> float:
        """Simplex-UKF update (4-3)–(4-5), (3-9) with the range z (m) of anchor index ``anchor``.

        Returns the innovation z − ȳ (m), or NaN if the Mahalanobis gate rejected the range (the
        state is then unchanged; ``last_innovation`` still holds z − ȳ). Compiled
        (``augmented_range_update``); ``compiled = False``: the numpy code of
        ``_update_range_reference``."""
        if not self.compiled:
            return self._update_range_reference(anchor, z)
        a = int(anchor)
        path = self.path
        dx = np.empty(self.n_states)
        status, innovation, P_y = augmented_range_update(
            self.P, self.p, self.theta, a, self._sigma_set, self.anchors[a], float(z),
            (self.uwb_noise ** 2, 0.0 if self.mahalanobis_gate is None else self.mahalanobis_gate),
            path.compiled_tables(), self._half, float(self.eta), dx)
        if status == 2:
            raise np.linalg.LinAlgError(f"P̃_ss of anchor {a} is not positive definite")
        self.last_innovation = innovation
        self.last_innovation_var = P_y
        if status == 1:
            self.last_rejected = True
            self.n_rejected += 1
            return math.nan
        self.last_rejected = False
        self.n_range_updates += 1
        self._apply(dx)
        return innovation

    def _update_range_reference(self, anchor: int, z: float) -> float:
        """``update_range`` in numpy and LAPACK (dpotrf, dtrtrs, dger): the reference."""
        a = int(anchor)
        nb = self.n_basis
        P = self.P
        lo = 9 + a * nb
        s = self._s_buf
        s[:3] = self.p
        s[3:] = self.theta[a * nb: (a + 1) * nb]
        Pss = P.take(self._ss_flat[a])
        # U upper triangular with U Uᵀ = P̃_ss: U = J chol(J P̃_ss J) J (J: reversal)
        Lr, info = lapack.dpotrf(Pss[::-1, ::-1], lower=1, clean=1)
        if info != 0:  # lost definiteness by round-off: symmetrise P̃, retry with a tiny jitter
            P = self.P = 0.5 * (P + P.T)
            Pss = P.take(self._ss_flat[a])
            Pss[np.diag_indices_from(Pss)] += 1e-12 * max(np.trace(Pss), 1e-300)
            Lr, info = lapack.dpotrf(Pss[::-1, ::-1], lower=1, clean=1)
            if info != 0:
                raise np.linalg.LinAlgError(f"P̃_ss of anchor {a} is not positive definite (dpotrf info {info})")
        U = Lr[::-1, ::-1]
        pts = s + self._Zt @ U.T  # (k + 1, k): the distinct s-parts of the sigma points
        pos = pts[:, :3]
        if nb == 1:
            b = pts[:, 3]  # h(η) = 1: no path lookup needed
        else:
            H = self.parametrization.regressors(self._sigma_eta(pos))
            b = np.einsum("ij,ij->i", H, pts[:, 3:])
        d = self.anchors[a] - pos
        y = np.sqrt(np.einsum("ij,ij->i", d, d)) + b  # (4-2) at every sigma point
        w = self._w
        y_bar = float(w @ y)  # (4-3)
        dy = y - y_bar
        wdy = w * dy
        P_y = float(wdy @ dy) + self.uwb_noise ** 2  # (4-4)
        innovation = float(z) - y_bar
        self.last_innovation = innovation
        self.last_innovation_var = P_y
        gate = self.mahalanobis_gate
        if gate is not None and innovation * innovation > gate * gate * P_y:
            self.last_rejected = True
            self.n_rejected += 1
            return math.nan
        self.last_rejected = False
        self.n_range_updates += 1
        # (4-5) via (*): P̃_sy = U a, a = Σ w_j z_j dy_j; P̃_xy = P̃_{:,s} P̃_ss⁻¹ P̃_sy = P̃_{:,s} U⁻ᵀ a
        av = self._Z @ wdy
        vr, _ = lapack.dtrtrs(Lr, av[::-1], lower=1, trans=1)  # Lrᵀ (J v) = J a
        v = vr[::-1]
        P_xy = P[:, :3] @ v[:3] + P[:, lo: lo + nb] @ v[3:]
        K = P_xy / P_y  # (3-9)
        self._apply(K * innovation)
        # P̃ ← P̃ − K P̃_y Kᵀ, in place (rank-1 BLAS update on the F-ordered transpose view)
        self.P = blas.dger(-P_y, K, K, a=P.T, overwrite_a=1).T
        return innovation


def make_sbe(framework: str, path, anchors, config: EstimatorConfig | None = None, position=None,
             **overrides) -> SequentialBiasEstimator:
    """The estimator of an SBE framework by name:

    ``sbe`` N_b = 11 (4-1-1), ``sbe-3`` N_b = 3, ``sbe-const`` N_b = 1 (F-4), ``sbe-const-md``
    N_b = 1 with the Mahalanobis gate 3.0 (F-4, [18]); all with the thesis's tuning Σuwb = 0.08²,
    Σbias = (4e-6)² per step, P̃0(θ) = 0.001². path: ReferencePath; anchors (A, 3) m;
    config: EstimatorConfig; position (3,) m initial estimate. ``overrides`` go to
    SequentialBiasEstimator (e.g. ``initial_bias_std``, ``bias_process_std``, ``sigma_points``).
    """
    try:
        kwargs = dict(SBE_FRAMEWORKS[framework])
    except KeyError:
        raise ValueError(f"unknown SBE framework {framework!r}; known: {', '.join(SBE_FRAMEWORKS)}") from None
    kwargs.update(overrides)
    return SequentialBiasEstimator(path, anchors, config, position=position, **kwargs)
