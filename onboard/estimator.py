"""The online state estimator of section 3-1: EKF prediction, barometer and UKF range updates.

State x = (p, v, R(δ)) (3-1): position p (3,) m and velocity v (3,) m/s in the world frame (z up),
attitude R (3, 3) body → world carried as a nominal rotation with a 3-vector error δ in the body
frame, R_true = R · exp([[δ]]×) (the error-state form of the thesis's reference [18]). The filter
covariance P (9, 9) is over (δp, δv, δ). The gyro is used directly as the angular velocity.

* ``predict``: (3-2) discretised over one estimator step with the IMU samples of that step
  averaged; Q from Σacc, Σgyr scaled for the averaging (appendix C's values are per sample).
* ``update_baro``: linear Kalman update with (3-3), the altitude corrected by the barometer
  offset o_bar that the offboard side estimates.
* ``update_range``: the unscented update (3-5)–(3-9) with 2n sigma points from nP = LLᵀ, the bias
  profile's mean b̄ and variance σ² evaluated at every sigma point's path variable η(p⁽ⁱ⁾).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.rotation import GRAVITY as _G, skew, so3_exp

GRAVITY = np.array(_G)  # m/s², world frame (z up)
_I3 = np.eye(3)

__all__ = ["EstimatorConfig", "OnlineEstimator", "unscented_range_update"]


@dataclass(frozen=True)
class EstimatorConfig:
    """Noise levels and initial uncertainty of the online estimator (appendix C defaults).

    accel_noise: σ_acc, m/s² per IMU sample (Σacc = σ² I). gyro_noise: σ_gyr, rad/s per sample.
    imu_samples_per_step: IMU samples averaged into one estimator step (1 kHz / 200 Hz = 5).
    baro_noise: σ_bar, m. uwb_noise: σ_uwb, m (LOS). initial_position_std m,
    initial_velocity_std m/s, initial_attitude_std rad: P0. baro_drift: m/√s, how fast the
    barometer's offset is expected to wander (a random walk); the vehicle uses it to judge how
    well its own offset still holds (``onboard.runner.VehicleRunner.apply_update``). Default
    0.01 m/√s (~8 cm a minute, the simulator's default drift): with 0 a vehicle that once took a
    server's offset would trust it forever and stop following the barometer's real drift
    (measured on a 10-lap A-real replay: laps 7–10 median error 0.19–0.31 m against 0.10–0.16 m).
    """

    accel_noise: float = 3.4
    gyro_noise: float = 0.14
    imu_samples_per_step: int = 5
    baro_noise: float = 0.44
    uwb_noise: float = 0.05
    initial_position_std: float = 0.1
    initial_velocity_std: float = 0.1
    initial_attitude_std: float = 0.05
    baro_drift: float = 0.01


def unscented_range_update(x_p, P, anchor, z, noise_var, bias_at=None):
    """One UKF range update (3-5)–(3-9) on a state whose first three components are position.

    x_p: (3,) prior position, m. P: (n, n) prior covariance, position first. anchor: (3,) m.
    z: measured range, m. noise_var: Σuwb, m². bias_at: None (no bias) or a function mapping
    sigma-point positions (k, 3) to (b̄ (k,), σ² (k,)), both in m / m².

    Sigma points x⁽ⁱ⁾ = x⁻ ± (columns of L), nP = LLᵀ (lower Cholesky), weights 1/(2n) (3-6).
    Computed exactly but cheaply: with position first, only the first three column pairs of L
    move the position, so the other 2(n − 3) sigma points share the prior position and the
    measurement model is evaluated at 7 distinct positions. Those three columns are
    [L₁₁; L₂₁] = nP[:, :3] L₁₁⁻ᵀ with L₁₁ = chol(nP₁₁), so (3-8) needs only the 3×3 factor:
    P_xy = nP[:, :3] L₁₁⁻ᵀ w, w_j = (y⁽ʲ⁺⁾ − y⁽ʲ⁻⁾)/(2n).

    Returns (dx (n,), P_post (n, n), innovation z − ȳ, P_y).
    """
    n = P.shape[0]
    # 3×3 Cholesky of n·P_pp on floats (numpy's per-call cost exceeds the arithmetic here)
    a00, a01, a02 = n * P[0, 0], n * P[0, 1], n * P[0, 2]
    a11, a12, a22 = n * P[1, 1], n * P[1, 2], n * P[2, 2]
    d0 = a00
    if not d0 > 0.0:  # also NaN; a negative pivot would make ** 0.5 complex
        raise _not_positive_definite(P)
    l00 = d0 ** 0.5
    l10, l20 = a01 / l00, a02 / l00
    d1 = a11 - l10 * l10
    if not d1 > 0.0:
        raise _not_positive_definite(P)
    l11 = d1 ** 0.5
    l21 = (a12 - l20 * l10) / l11
    d2 = a22 - l20 * l20 - l21 * l21
    if not d2 > 0.0:
        raise _not_positive_definite(P)
    l22 = d2 ** 0.5
    Lp = np.array([[l00, l10, l20], [0.0, l11, l21], [0.0, 0.0, l22]])  # row j: column j of L₁₁
    pts = np.empty((7, 3))
    pts[0] = x_p
    pts[1:4] = x_p + Lp
    pts[4:7] = x_p - Lp
    diff = anchor - pts
    y = np.sqrt((diff * diff).sum(1))
    if bias_at is not None:
        b_mean, b_var = bias_at(pts)
        y = y + b_mean
        var_mean = (2 * (n - 3) * b_var[0] + b_var[1:].sum()) / (2 * n)
    else:
        var_mean = 0.0
    y = y.tolist()
    # pts[0] stands for 2(n − 3) sigma points, pts[1:7] for one each
    m0 = 2 * (n - 3)
    y_bar = (m0 * y[0] + sum(y[1:])) / (2 * n)
    dy = [v - y_bar for v in y]
    P_y = (m0 * dy[0] ** 2 + sum(d * d for d in dy[1:])) / (2 * n) + var_mean + noise_var  # (3-7)
    w0, w1, w2 = [(dy[1 + j] - dy[4 + j]) / (2 * n) for j in range(3)]
    # u = L₁₁⁻ᵀ w (back substitution with the upper-triangular L₁₁ᵀ)
    u2 = w2 / l22
    u1 = (w1 - l21 * u2) / l11
    u0 = (w0 - l10 * u1 - l20 * u2) / l00
    P_xy = P[:, :3] @ np.array([n * u0, n * u1, n * u2])  # (3-8)
    K = P_xy / P_y  # (3-9)
    innovation = z - y_bar
    dx = K * innovation
    P_post = P - np.outer(K, K) * P_y
    return dx, P_post, innovation, P_y


def _not_positive_definite(P) -> np.linalg.LinAlgError:
    return np.linalg.LinAlgError(
        "the position covariance P[:3, :3] is not positive definite "
        f"(diagonal {np.diag(P)[:3].tolist()} m²): the estimator has lost its uncertainty model")


class OnlineEstimator:
    """EKF + UKF online estimator (section 3-1) at the estimator rate.

    Parameters
    ----------
    path : protocol.path.ReferencePath, for the path variable of sigma points.
    anchor_positions : (A, 3) m.
    config : EstimatorConfig.
    position, velocity : (3,) initial estimate; attitude : (3, 3) initial R.

    Explicit state: ``p``, ``v``, ``R``, ``P``, ``eta`` (last path variable, m), ``bias``
    (a protocol.bias.BiasProfiles or None: no bias; a framework that applies only the variance
    or only the mean gets the other profile zeroed, ``onboard.link.profiles_from_update``),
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
        self.P = np.diag([c.initial_position_std ** 2] * 3 + [c.initial_velocity_std ** 2] * 3
                         + [c.initial_attitude_std ** 2] * 3)
        self.eta = float(eta) if eta is not None else float(path.path_variable(self.p)[0])
        self.bias = None
        self.baro_offset = 0.0
        self._acc_var = c.accel_noise ** 2 / c.imu_samples_per_step
        self._gyr_var = c.gyro_noise ** 2 / c.imu_samples_per_step
        self._uwb_var = c.uwb_noise ** 2
        self._baro_var = c.baro_noise ** 2
        self._q_dt = None
        self._F = np.eye(9)
        self._F_dt = None

    # -------------------------------------------------------------- prediction (3-2)
    def predict(self, acc, gyro, dt: float):
        """EKF prediction over dt (s) with the step's mean specific force acc (3,) m/s² (body) and
        mean body rate gyro (3,) rad/s."""
        R = self.R
        a_world = R @ acc + GRAVITY
        self.p = self.p + dt * self.v + (0.5 * dt * dt) * a_world
        self.v = self.v + dt * a_world
        dR = so3_exp(gyro * dt)
        self.R = R @ dR
        Ra = R @ skew(acc)
        F = self._F
        if dt != self._F_dt:
            F[0:3, 3:6] = dt * _I3
            self._F_dt = dt
        F[0:3, 6:9] = (-0.5 * dt * dt) * Ra
        F[3:6, 6:9] = -dt * Ra
        F[6:9, 6:9] = dR.T  # exp(−[[ω dt]]×)
        self.P = F @ self.P @ F.T + self._process_noise(dt)

    def _process_noise(self, dt: float) -> np.ndarray:
        """Q (9, 9) of one step: acceleration noise into p (½dt²) and v (dt), gyro into δ (dt)."""
        if dt != self._q_dt:
            qa = self._acc_var
            Q = np.zeros((9, 9))
            Q[0:3, 0:3] = (0.25 * dt ** 4 * qa) * _I3
            Q[0:3, 3:6] = Q[3:6, 0:3] = (0.5 * dt ** 3 * qa) * _I3
            Q[3:6, 3:6] = (dt * dt * qa) * _I3
            Q[6:9, 6:9] = (dt * dt * self._gyr_var) * _I3
            self._q, self._q_dt = Q, dt
        return self._q

    # -------------------------------------------------------------- barometer (3-3)
    def update_baro(self, altitude: float):
        """Linear Kalman update with a barometer altitude (m), corrected by ``baro_offset``."""
        P = self.P
        innovation = altitude - self.baro_offset - self.p[2]
        s = P[2, 2] + self._baro_var
        K = P[:, 2] / s
        self._apply(K * innovation)
        self.P = P - np.outer(K, P[2, :])

    # -------------------------------------------------------------- range (3-4)–(3-9)
    def update_range(self, anchor: int, z: float) -> float:
        """Unscented range update with the measurement z (m) of anchor index ``anchor``.

        Returns the innovation z − ȳ (m)."""
        bias = self.bias
        bias_at = None
        if bias is not None:
            def bias_at(pts):
                eta = self.path.closest(pts, eta_guess=self.eta, window=0.5).eta
                return bias.mean_and_variance(anchor, eta)

        dx, self.P, innovation, _ = unscented_range_update(
            self.p, self.P, self.anchors[anchor], z, self._uwb_var, bias_at)
        self._apply(dx)
        return innovation

    def _apply(self, dx):
        self.p = self.p + dx[0:3]
        self.v = self.v + dx[3:6]
        self.R = self.R @ so3_exp(dx[6:9])
