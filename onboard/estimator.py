"""The online state estimator of section 3-1: EKF prediction, barometer and UKF range updates.

State x = (p, v, R(δ)) (3-1): position p (3,) m and velocity v (3,) m/s in the world frame (z up),
attitude R (3, 3) body → world carried as a nominal rotation with a 3-vector error δ in the body
frame, R_true = R · exp([[δ]]×) (the error-state form of the thesis's reference [18]). The filter
covariance P (9, 9) is over (δp, δv, δ). The gyro is used directly as the angular velocity.

Not in the thesis: with ``EstimatorConfig.gyro_bias_std`` > 0 the state also carries the
gyroscope's bias b_g (3,) rad/s (the angular velocity is gyro − b_g) and P is (12, 12) over
(δp, δv, δ, δb_g), the usual extension of an inertial filter. A real MEMS gyroscope keeps a
residual bias after its turn-on calibration; the thesis's filter turns it into a steady tilt
error that the controller flies (onboard/README.md gives the numbers). Off by default: the
thesis's set-ups (A, B) have no gyro bias and fly the nine-state filter.

* ``predict``: (3-2) discretised over one estimator step with the IMU samples of that step
  averaged; Q from Σacc, Σgyr scaled for the averaging (appendix C's values are per sample).
* ``update_baro``: linear Kalman update with (3-3), the altitude corrected by the barometer
  offset o_bar that the offboard side estimates.
* ``update_range``: the unscented update (3-5)–(3-9) with 2n sigma points from nP = LLᵀ, the bias
  profile's mean b̄ and variance σ² evaluated at every sigma point's path variable η(p⁽ⁱ⁾); a
  TDOA range difference (``uwb_ibe.protocol.ranging``) the same update with the measurement
  ‖p_B − p‖ − ‖p_A − p‖, the mean b̄_B − b̄_A and the variance σ²_B + σ²_A at every sigma point.

The arithmetic of each step is compiled in ``uwb_ibe.onboard.filter_kernels``. ``FilterArrays`` is the
estimator as compiled loops take it, and ``online_predict``, ``filter_height_update``,
``online_range_update`` are its periods in place on those arrays.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from uwb_ibe.onboard.filter_kernels import (_NO_BIAS, apply_correction, linear_height_update, predict_state,
                                    sigma_positions, unscented_difference_update_from, unscented_update_from,
                                    unscented_update_no_bias)
from uwb_ibe.protocol.bias import NO_BIAS_TABLES, BiasTables, profile_mean_and_variance
from uwb_ibe.protocol.path import PathTables, local_path_variable
from uwb_ibe.protocol.ranging import TWR
from uwb_ibe.protocol.spec import SettingError, check, setting
from uwb_ibe.protocol.tuning import VEHICLE_TUNING_KEYS, TuningError, vehicle_setting

_I3 = np.eye(3)

__all__ = ["EstimatorConfig", "OnlineEstimator", "unscented_range_update", "config_with_tuning",
           "FilterArrays", "FilterWork", "filter_work", "online_predict", "filter_height_update",
           "online_range_update", "online_difference_update", "correct_state", "difference_bias"]


@dataclass(frozen=True)
class EstimatorConfig:
    """Noise levels and initial uncertainty of the online estimator (appendix C defaults).

    Each setting is declared once (``uwb_ibe.protocol.spec.setting``) and checked however the config is
    built; the vehicle's noise and gyro-bias settings are the hello tuning keys of the same names
    (``uwb_ibe.protocol.tuning.VEHICLE_TUNING_KEYS``, declared in ``uwb_ibe.protocol.tuning``: the offboard MAP
    takes the same quantities with the same bounds).

    accel_std: σ_acc, m/s² per IMU sample (Σacc = σ² I). gyro_std: σ_gyr, rad/s per sample.
    imu_samples_per_step: IMU samples averaged into one estimator step (1 kHz / 200 Hz = 5).
    baro_std: σ_bar, m. uwb_std: σ_uwb, m (LOS). initial_position_std m,
    initial_velocity_std m/s, initial_attitude_std rad: P0. baro_drift: m/√s, how fast the
    barometer's offset is expected to wander (a random walk); the vehicle uses it to judge how
    well its own offset still holds (``uwb_ibe.onboard.runner.VehicleRunner.apply_update``). Default
    0.01 m/√s (~8 cm a minute, the simulator's default drift): with 0 a vehicle that once took a
    server's offset would trust it forever and stop following the barometer's real drift.
    gyro_bias_std: rad/s, the prior std of the gyroscope-bias state on each axis (its initial
    estimate is 0). gyro_bias_walk: rad/s/√s, the random walk of that bias. Both 0 (the
    default): no such state, the thesis's nine-state filter; either above 0 adds it.
    """

    accel_std: float = vehicle_setting("accel_std")
    gyro_std: float = vehicle_setting("gyro_std")
    imu_samples_per_step: int = setting(5, "-", "IMU samples averaged into one estimator step", low=1)
    baro_std: float = vehicle_setting("baro_std")
    uwb_std: float = vehicle_setting("uwb_std")
    initial_position_std: float = setting(0.1, "m", "initial position std (P0)", low=0.0, low_open=True)
    initial_velocity_std: float = setting(0.1, "m/s", "initial velocity std (P0)", low=0.0, low_open=True)
    initial_attitude_std: float = setting(0.05, "rad", "initial attitude std (P0)", low=0.0, low_open=True)
    baro_drift: float = setting(0.01, "m/√s", "expected random walk of the barometer's offset", low=0.0)
    gyro_bias_std: float = vehicle_setting("gyro_bias_std")
    gyro_bias_walk: float = vehicle_setting("gyro_bias_walk")

    def __post_init__(self):
        check(self)

    @property
    def has_gyro_bias_state(self) -> bool:
        """Whether the filter carries the gyroscope's bias (either gyro-bias setting above 0)."""
        return self.gyro_bias_std > 0.0 or self.gyro_bias_walk > 0.0


def config_with_tuning(config: EstimatorConfig, tuning: dict) -> EstimatorConfig:
    """``config`` with the values of ``tuning``'s VEHICLE_TUNING_KEYS (other keys are ignored).
    TuningError naming the key (``tuning.KEY ...``) for a value its declaration refuses."""
    changes = {k: tuning[k] for k in VEHICLE_TUNING_KEYS if k in tuning}
    if not changes:
        return config
    try:
        return dataclasses.replace(config, **changes)
    except SettingError as exc:
        raise TuningError(f"tuning.{exc}") from None


def unscented_range_update(x_p, P, anchor, z, noise_var, bias_at=None, reference=None):
    """One UKF range update (3-5)–(3-9) on a state whose first three components are position.

    x_p: (3,) prior position, m. P: (n, n) prior covariance, position first. anchor: (3,) m.
    z: measured range, m. noise_var: Σuwb, m². bias_at: None (no bias) or a function mapping
    sigma-point positions (k, 3) to (b̄ (k,), σ² (k,)), both in m / m². reference: None (a
    two-way range), or the position (3,) m of a TDOA range difference's reference anchor A: z is
    then ‖p_B − p‖ − ‖p_A − p‖ + bias, and bias_at gives the difference's mean and variance
    (``difference_bias``).

    Sigma points x⁽ⁱ⁾ = x⁻ ± (columns of L), nP = LLᵀ (lower Cholesky), weights 1/(2n) (3-6).
    Computed exactly but cheaply: with position first, only the first three column pairs of L
    move the position, so the other 2(n − 3) sigma points share the prior position and the
    measurement model is evaluated at 7 distinct positions. Those three columns are
    [L₁₁; L₂₁] = nP[:, :3] L₁₁⁻ᵀ with L₁₁ = chol(nP₁₁), so (3-8) needs only the 3×3 factor:
    P_xy = nP[:, :3] L₁₁⁻ᵀ w, w_j = (y⁽ʲ⁺⁾ − y⁽ʲ⁻⁾)/(2n).

    The arithmetic is compiled (``sigma_positions`` and ``unscented_update_from``, numba);
    their ``.py_func`` is the same code in Python. Returns (dx (n,), P_post (n, n),
    innovation z − ȳ, P_y).
    """
    P = np.ascontiguousarray(P, dtype=np.float64)
    dx = np.empty(P.shape[0])
    P_post = np.empty_like(P)
    if bias_at is None and reference is None:  # one compiled call
        ok, innovation, P_y = unscented_update_no_bias(np.asarray(x_p, dtype=np.float64), P,
                                                       np.asarray(anchor, dtype=np.float64), float(z),
                                                       float(noise_var), dx, P_post)
        if not ok:
            raise not_positive_definite(P)
        return dx, P_post, innovation, P_y
    pts = np.empty((7, 3))
    chol = np.empty(6)
    if not sigma_positions(np.asarray(x_p, dtype=np.float64), P, pts, chol):
        raise not_positive_definite(P)
    if bias_at is not None:
        b_mean, b_var = bias_at(pts)
        b_mean = np.asarray(b_mean, dtype=np.float64)
        b_var = np.asarray(b_var, dtype=np.float64)
        with_bias = True
    else:
        b_mean = b_var = _NO_BIAS
        with_bias = False
    if reference is None:
        innovation, P_y = unscented_update_from(P, pts, chol, np.asarray(anchor, dtype=np.float64), float(z),
                                                float(noise_var), b_mean, b_var, with_bias, dx, P_post)
    else:
        innovation, P_y = unscented_difference_update_from(
            P, pts, chol, np.asarray(anchor, dtype=np.float64), np.asarray(reference, dtype=np.float64), float(z),
            float(noise_var), b_mean, b_var, with_bias, dx, P_post)
    return dx, P_post, innovation, P_y


def difference_bias(bias, anchor: int, reference: int, eta):
    """The bias of a measurement at path variables eta (k,) m: (b̄ (k,) m, σ² (k,) m²) of
    ``anchor`` (a ``BiasProfiles``) for a two-way range (reference TWR), and for a TDOA range
    difference b̄_B − b̄_A and σ²_B + σ²_A (B = anchor, A = reference; each variance floored)."""
    mean, var = bias.mean_and_variance(anchor, eta)
    if reference < 0:
        return mean, var
    mean_a, var_a = bias.mean_and_variance(reference, eta)
    return mean - mean_a, var + var_a



def not_positive_definite(P) -> np.linalg.LinAlgError:
    """The error of a range update whose P (n, n) has lost the positive definiteness of its position block."""
    return np.linalg.LinAlgError(
        "the position covariance P[:3, :3] is not positive definite "
        f"(diagonal {np.diag(P)[:3].tolist()} m²): the estimator has lost its uncertainty model")


class FilterWork(NamedTuple):
    """Scratch of the compiled filter periods (``filter_work``): p, v (3,), R (3, 3), P (n, n),
    P9 and P9_new (9, 9), dx (n,), the sigma positions pts (7, 3), their factor chol (6,), their
    η, b̄ and σ² (7,) each, rate (3,); ref_mean, ref_var (7,): a TDOA reference anchor's b̄ and σ²."""

    p: np.ndarray
    v: np.ndarray
    R: np.ndarray
    P: np.ndarray
    P9: np.ndarray
    P9_new: np.ndarray
    dx: np.ndarray
    pts: np.ndarray
    chol: np.ndarray
    eta7: np.ndarray
    b_mean: np.ndarray
    b_var: np.ndarray
    rate: np.ndarray
    ref_mean: np.ndarray
    ref_var: np.ndarray


def filter_work(n: int) -> FilterWork:
    """Fresh scratch for a filter of n states."""
    return FilterWork(np.empty(3), np.empty(3), np.empty((3, 3)), np.empty((n, n)), np.empty((9, 9)),
                      np.empty((9, 9)), np.empty(n), np.empty((7, 3)), np.empty(6), np.empty(7), np.empty(7),
                      np.empty(7), np.empty(3), np.empty(7), np.empty(7))


class FilterArrays(NamedTuple):
    """An estimator as the compiled filter periods take it (``OnlineEstimator.compiled_arrays``;
    the same type for the SBE, ``uwb_ibe.onboard.sbe``): its state p (3,) m, v (3,) m/s, R (3, 3), P
    (n, n), extra (n − 9,) the states after the first nine (the gyro bias rad/s, or the SBE's θ
    m), f (4,) [η m, barometer offset m, last innovation m, its variance m²], i (3,) [range
    updates, rejections, last rejected] (the SBE's counters); Q (n, n) the process noise of one
    period, F (n, n) the Jacobian's scratch, anchors (A, 3) m; c (4,) [Σuwb m², Σbar m², the
    Mahalanobis gate (0: none), Σbias m² per step]; augmented: n > 9; sbe: the SBE's steps
    (``uwb_ibe.onboard.sbe_kernels``: ``sbe_predict``, ``sbe_range_update``); bias: the profiles
    (``BiasTables``, kind −1: none); nb N_b, half the samples of the sigma points' η window, Zt
    (k + 1, k), w (k + 1,), omega, is_cos (N_b,): the SBE's sigma set and regressors (empty
    otherwise); path: its tables; work: ``FilterWork``."""

    p: np.ndarray
    v: np.ndarray
    R: np.ndarray
    P: np.ndarray
    extra: np.ndarray
    f: np.ndarray
    i: np.ndarray
    Q: np.ndarray
    F: np.ndarray
    anchors: np.ndarray
    c: np.ndarray
    augmented: bool
    sbe: bool
    bias: BiasTables
    nb: int
    half: int
    Zt: np.ndarray
    w: np.ndarray
    omega: np.ndarray
    is_cos: np.ndarray
    path: PathTables
    work: FilterWork


_NO_SIGMA_SET = (np.zeros((0, 0)), np.zeros(0), np.zeros(0), np.zeros(0, dtype=np.bool_))


class OnlineEstimator:
    """EKF + UKF online estimator (section 3-1) at the estimator rate.

    Parameters
    ----------
    path : uwb_ibe.protocol.path.ReferencePath, for the path variable of sigma points.
    anchor_positions : (A, 3) m.
    config : EstimatorConfig.
    position, velocity : (3,) initial estimate; attitude : (3, 3) initial R.

    Explicit state: ``p``, ``v``, ``R``, ``gyro_bias`` ((3,) rad/s; zeros and not estimated when
    the config has no gyro-bias state), ``P`` (n, n) with n = ``n_states`` (9, or 12 with the
    gyro bias), ``eta`` (last path variable, m), ``bias``
    (a uwb_ibe.protocol.bias.BiasProfiles or None: no bias; a framework that applies only the variance
    or only the mean gets the other profile zeroed, ``uwb_ibe.onboard.link.profiles_from_update``),
    ``baro_offset`` (m).
    """

    def __init__(self, path, anchor_positions, config: EstimatorConfig | None = None,
                 position=None, velocity=None, attitude=None, eta: float | None = None):
        self.path = path
        self.anchors = np.asarray(anchor_positions, dtype=np.float64)
        self.config = config or EstimatorConfig()
        c = self.config
        self.p = np.array(position if position is not None else path.position(0.0)[0], dtype=np.float64)
        self.v = np.array(velocity if velocity is not None else np.zeros(3), dtype=np.float64)
        self.R = np.array(attitude if attitude is not None else np.eye(3), dtype=np.float64)
        self.gyro_bias = np.zeros(3)
        self.estimates_gyro_bias = c.has_gyro_bias_state
        n = self.n_states = self._n_filter = 12 if self.estimates_gyro_bias else 9
        self.P = np.diag([c.initial_position_std ** 2] * 3 + [c.initial_velocity_std ** 2] * 3
                         + [c.initial_attitude_std ** 2] * 3 + [c.gyro_bias_std ** 2] * (n - 9))
        self.eta = float(eta) if eta is not None else float(path.path_variable(self.p)[0])
        self.bias = None
        self.baro_offset = 0.0
        self._acc_var = c.accel_std ** 2 / c.imu_samples_per_step
        self._gyr_var = c.gyro_std ** 2 / c.imu_samples_per_step
        self._uwb_var = c.uwb_std ** 2
        self._baro_var = c.baro_std ** 2
        self._gyro_walk_var = c.gyro_bias_walk ** 2
        self._q_dt = None
        self._F = np.eye(n)

    # -------------------------------------------------------------- prediction (3-2)
    def predict(self, acc, gyro, dt: float):
        """EKF prediction over dt (s) with the step's mean specific force acc (3,) m/s² (body) and
        mean body rate gyro (3,) rad/s (compiled: ``predict_state``); with a gyro-bias state the
        rate is gyro − ``gyro_bias``."""
        # new arrays, never written in place: the lap log keeps references to the old ones
        n = self._n_filter
        p, v, R, P = np.empty(3), np.empty(3), np.empty((3, 3)), np.empty((n, n))
        rate = np.asarray(gyro, dtype=np.float64)
        if self.estimates_gyro_bias:
            rate = rate - self.gyro_bias
        predict_state(self.p, self.v, self.R, self.P, np.asarray(acc, dtype=np.float64),
                      rate, float(dt), self._process_noise(dt), self._F, p, v, R, P)
        self.p, self.v, self.R, self.P = p, v, R, P

    def _process_noise(self, dt: float) -> np.ndarray:
        """Q (n, n) of one step: acceleration noise into p (½dt²) and v (dt), gyro into δ (dt),
        and with a gyro-bias state its random walk into b_g (dt)."""
        if dt != self._q_dt:
            qa = self._acc_var
            n = self._n_filter
            Q = np.zeros((n, n))
            Q[0:3, 0:3] = (0.25 * dt ** 4 * qa) * _I3
            Q[0:3, 3:6] = Q[3:6, 0:3] = (0.5 * dt ** 3 * qa) * _I3
            Q[3:6, 3:6] = (dt * dt * qa) * _I3
            Q[6:9, 6:9] = (dt * dt * self._gyr_var) * _I3
            if n > 9:
                Q[9:12, 9:12] = (dt * self._gyro_walk_var) * _I3
            self._q, self._q_dt = Q, dt
        return self._q

    # -------------------------------------------------------------- barometer (3-3)
    def update_baro(self, altitude: float):
        """Linear Kalman update with a barometer altitude (m), corrected by ``baro_offset``."""
        P = self.P
        dx = np.empty(P.shape[0])
        P_post = np.empty_like(P)
        linear_height_update(P, float(altitude - self.baro_offset - self.p[2]), self._baro_var, dx, P_post)
        self._apply(dx)
        self.P = P_post

    # -------------------------------------------------------------- range (3-4)–(3-9)
    def update_range(self, anchor: int, z: float, reference: int = TWR) -> float:
        """Unscented range update with the measurement z (m) of anchor index ``anchor``; for a
        TDOA range difference ``reference`` is the anchor whose distance it subtracts.

        Returns the innovation z − ȳ (m)."""
        bias = self.bias
        bias_at = None
        if bias is not None:
            def bias_at(pts):
                return difference_bias(bias, anchor, reference, self.path.path_variable_near(pts, self.eta, 0.5))

        dx, self.P, innovation, _ = unscented_range_update(
            self.p, self.P, self.anchors[anchor], z, self._uwb_var, bias_at,
            None if reference < 0 else self.anchors[reference])
        self._apply(dx)
        return innovation

    def _apply(self, dx):
        """x ⊕ dx: p += dx[0:3], v += dx[3:6], R ← R exp([[dx[6:9]]]×) (new arrays); with a
        gyro-bias state b_g += dx[9:12]."""
        self._apply_nine(dx)
        if self.estimates_gyro_bias:
            self.gyro_bias = self.gyro_bias + dx[9:12]

    def _apply_nine(self, dx):
        """The correction of (p, v, R) by dx[:9] (new arrays)."""
        p, v, R = np.empty(3), np.empty(3), np.empty((3, 3))
        apply_correction(self.p, self.v, self.R, np.asarray(dx, dtype=np.float64), p, v, R)
        self.p, self.v, self.R = p, v, R

    # -------------------------------------------------------------- compiled periods
    def compiled_arrays(self, dt: float, path_tables: PathTables) -> FilterArrays:
        """The estimator as the compiled filter periods take it (``FilterArrays``) for periods of
        dt s: copies of its state (``load_compiled_arrays`` takes them back; the lap log keeps
        references to the old arrays), its constants, the path's tables."""
        n = self._n_filter
        bias = self.bias.compiled_tables() if self.bias is not None else NO_BIAS_TABLES
        return FilterArrays(self.p.copy(), self.v.copy(), self.R.copy(), self.P.copy(),
                            self.gyro_bias.copy() if self.estimates_gyro_bias else np.zeros(0),
                            np.array([self.eta, self.baro_offset, 0.0, 0.0]), np.zeros(3, dtype=np.int64),
                            self._process_noise(dt), self._F, np.ascontiguousarray(self.anchors, dtype=np.float64),
                            np.array([self._uwb_var, self._baro_var, 0.0, 0.0]), n > 9, False, bias, 0,
                            self.path.half_window(0.5), *_NO_SIGMA_SET, path_tables, filter_work(n))

    def load_compiled_arrays(self, arrays: FilterArrays) -> None:
        """Take back the state of ``compiled_arrays`` after the compiled periods."""
        self.p, self.v, self.R, self.P = arrays.p, arrays.v, arrays.R, arrays.P
        self.eta = float(arrays.f[0])
        if self.estimates_gyro_bias:
            self.gyro_bias = arrays.extra


@njit(cache=True, inline="always")
def correct_state(est, dx):
    """x ⊕ dx (n,) in place on ``FilterArrays``: ``apply_correction`` of (p, v, R), and the states
    after the first nine (the gyro bias, the SBE's θ) += dx[9:]."""
    # the fields taken out first and the tuples not read again (see uwb_ibe.sim.world.world_period)
    correct_leaves(est.p, est.v, est.R, est.extra, est.augmented, dx, est.work.p, est.work.v, est.work.R)


@njit(cache=True)
def correct_leaves(p, v, R, extra, augmented, dx, wp, wv, wR):
    """``correct_state`` on the arrays of ``FilterArrays`` (p, v, R, extra, augmented) and of its
    ``FilterWork`` (p, v, R: scratch)."""
    apply_correction(p, v, R, dx, wp, wv, wR)
    for k in range(3):
        p[k] = wp[k]
        v[k] = wv[k]
        for j in range(3):
            R[k, j] = wR[k, j]
    if augmented:
        for i in range(extra.shape[0]):
            extra[i] += dx[9 + i]


@njit(cache=True)
def _copy_square(src, dst):
    """dst[:, :] = src (n, n) each."""
    for i in range(src.shape[0]):
        for j in range(src.shape[1]):
            dst[i, j] = src[i, j]


@njit(cache=True, inline="always")
def online_predict(est, acc, gyr, dt):
    """``OnlineEstimator.predict`` in place on ``FilterArrays``: (3-2) over dt s with the mean
    specific force acc (3,) m/s² and rate gyr (3,) rad/s (less the gyro bias, where estimated)."""
    p, v, R, P, extra, Q, F, augmented = est.p, est.v, est.R, est.P, est.extra, est.Q, est.F, est.augmented
    wp, wv, wR, wP, rate = est.work.p, est.work.v, est.work.R, est.work.P, est.work.rate
    for c in range(3):
        rate[c] = gyr[c] - extra[c] if augmented else gyr[c]
    predict_state(p, v, R, P, acc, rate, dt, Q, F, wp, wv, wR, wP)
    _copy_square(wP, P)
    for k in range(3):
        p[k] = wp[k]
        v[k] = wv[k]
        for j in range(3):
            R[k, j] = wR[k, j]


@njit(cache=True, inline="always")
def filter_height_update(est, altitude):
    """``update_baro`` in place on ``FilterArrays`` (either estimator): (3-3) with the altitude m
    less the barometer offset."""
    p, v, R, P, extra, f, c, augmented = est.p, est.v, est.R, est.P, est.extra, est.f, est.c, est.augmented
    dx, wp, wv, wR, wP = est.work.dx, est.work.p, est.work.v, est.work.R, est.work.P
    linear_height_update(P, altitude - f[1] - p[2], c[1], dx, wP)
    correct_leaves(p, v, R, extra, augmented, dx, wp, wv, wR)
    _copy_square(wP, P)


@njit(cache=True, inline="always")
def online_range_update(est, anchor, z):
    """``OnlineEstimator.update_range`` in place on ``FilterArrays``: (3-5)–(3-9) with the range z
    m of anchor index ``anchor``, the profiles' b̄ and σ² at the sigma points' η (within ±0.5 m
    of the estimator's). Returns (ok, z − ȳ): ok False where n P₁₁ is not positive definite
    (nothing changed)."""
    p, v, R, P, extra, f, c, augmented = est.p, est.v, est.R, est.P, est.extra, est.f, est.c, est.augmented
    anchor_p, bias, half, path = est.anchors[anchor], est.bias, est.half, est.path
    pts, chol, eta7, b_mean, b_var = est.work.pts, est.work.chol, est.work.eta7, est.work.b_mean, est.work.b_var
    dx, wp, wv, wR, wP = est.work.dx, est.work.p, est.work.v, est.work.R, est.work.P
    if not sigma_positions(p, P, pts, chol):
        return False, 0.0
    if bias.kind >= 0:
        local_path_variable(path.padded_points, path.padded_sq, path.table, path.pad, half, path.step,
                            path.length, pts, f[0], eta7)
        profile_mean_and_variance(bias.kind, bias.theta[anchor], eta7, path.length, bias.scale, bias.omega,
                                  bias.floor, b_mean, b_var)
        innovation, _ = unscented_update_from(P, pts, chol, anchor_p, z, c[0], b_mean, b_var, True, dx, wP)
    else:
        innovation, _ = unscented_update_from(P, pts, chol, anchor_p, z, c[0], _NO_BIAS, _NO_BIAS, False, dx, wP)
    correct_leaves(p, v, R, extra, augmented, dx, wp, wv, wR)
    _copy_square(wP, P)
    return True, innovation


@njit(cache=True, inline="always")
def online_difference_update(est, anchor, reference, z):
    """``online_range_update`` of a TDOA range difference z m (``uwb_ibe.protocol.ranging``):
    ‖p_B − p‖ − ‖p_A − p‖ with B = ``anchor``, A = ``reference``, the profiles' b̄_B − b̄_A and
    σ²_B + σ²_A at the sigma points' η. Returns (ok, z − ȳ) as ``online_range_update``."""
    p, v, R, P, extra, f, c, augmented = est.p, est.v, est.R, est.P, est.extra, est.f, est.c, est.augmented
    anchor_p, reference_p, bias, half, path = est.anchors[anchor], est.anchors[reference], est.bias, est.half, est.path
    pts, chol, eta7, b_mean, b_var = est.work.pts, est.work.chol, est.work.eta7, est.work.b_mean, est.work.b_var
    ref_mean, ref_var = est.work.ref_mean, est.work.ref_var
    dx, wp, wv, wR, wP = est.work.dx, est.work.p, est.work.v, est.work.R, est.work.P
    if not sigma_positions(p, P, pts, chol):
        return False, 0.0
    if bias.kind >= 0:
        local_path_variable(path.padded_points, path.padded_sq, path.table, path.pad, half, path.step,
                            path.length, pts, f[0], eta7)
        profile_mean_and_variance(bias.kind, bias.theta[anchor], eta7, path.length, bias.scale, bias.omega,
                                  bias.floor, b_mean, b_var)
        profile_mean_and_variance(bias.kind, bias.theta[reference], eta7, path.length, bias.scale, bias.omega,
                                  bias.floor, ref_mean, ref_var)
        for i in range(7):
            b_mean[i] -= ref_mean[i]
            b_var[i] += ref_var[i]
        innovation, _ = unscented_difference_update_from(P, pts, chol, anchor_p, reference_p, z, c[0], b_mean, b_var,
                                                         True, dx, wP)
    else:
        innovation, _ = unscented_difference_update_from(P, pts, chol, anchor_p, reference_p, z, c[0], _NO_BIAS,
                                                         _NO_BIAS, False, dx, wP)
    correct_leaves(p, v, R, extra, augmented, dx, wp, wv, wR)
    _copy_square(wP, P)
    return True, innovation
