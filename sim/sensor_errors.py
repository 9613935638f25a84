"""The realistic sensor error model: what a real arena adds to the thesis's white noise.

Every part is a scenario key (``[sensors.uwb]``, ``[sensors.imu]``, ``[[obstacles]] random_per_m``;
sim/README.md "Realistic errors") and is off by default, so setups A and B fly as before. The
parts draw from their own random generator (``World`` seeds it from the flight's seed), so
switching one on never changes the draws of the thesis's noise.

UWB (``UwbErrors``), added to the range after the bias field and the white noise Σuwb:

* per-anchor constant offsets drawn once per seed in ``offset_range``;
* an exponential excess of mean τ = ``los_excess_mean`` on every range (the LOS noise becomes
  ex-Gaussian: skewness 2τ³/(σ² + τ²)^{3/2});
* the **non-repeatable NLOS error** Σ_b σ_b T_b(x_a): σ_b = random_per_m[b] · L_b with L_b the
  obstructed length in box b as for the repeatable bias, x_a a unit Ornstein–Uhlenbeck process
  per anchor in the distance s travelled by the tag, corr(x(s), x(s + Δs)) = exp(−Δs/ℓ), so it
  is correlated within a pass and independent between passes a lap (≫ ℓ) apart; T_b the Tukey
  g-and-h transform with box b's ``random_skew`` g and ``random_tail`` h, standardised to mean 0
  and variance 1 (either sign; g > 0 a long positive tail, h heavy tails), so ``random_per_m`` is
  the std per metre whatever the shape (one box: std σ_b exactly; several: at most Σ_b σ_b);
* gross outliers with probability ``outlier_rate``, exponential size of mean ``outlier_scale``,
  negative with probability ``outlier_negative_share``;
* the tag-antenna orientation bias A_o · (u · d_b), d_b = Rᵀ(p_a − p)/‖p_a − p‖ the anchor's
  direction in the body frame;
* packet loss: a Gilbert–Elliott chain with long-run loss share ``drop_probability`` and mean
  burst length ``drop_burst_length`` ranges.

IMU (``ImuErrors``): turn-on biases (std per axis, drawn per seed), bias random walks updated
once per control period, and a first-order low-pass on the outputs (the white noise is given as
a density: the per-sample std is density·√rate, so a rate change does not change the physics).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.signal import lfilter, lfilter_zi

__all__ = ["tukey_gh", "tukey_gh_moments", "loss_transitions", "UwbErrors", "ImuErrors", "uwb_enabled",
           "imu_enabled", "los_noise_std"]


def tukey_gh(x, g, h, moments=None):
    """The Tukey g-and-h transform of standard normal draws x (any shape), standardised to mean 0
    and variance 1: T(x) = ((e^{g x} − 1)/g · e^{h x²/2} − μ)/σ with μ, σ² of tukey_gh_moments
    (g → 0: x e^{h x²/2}); g skews (g > 0: a long positive tail), h >= 0 thickens both tails.
    Monotone in x for h >= 0. So σ_r · T has std σ_r whatever the shape. ``moments``: the
    (μ, σ²) of tukey_gh_moments(g, h), when the caller has them already."""
    x = np.asarray(x, dtype=np.float64)
    core = np.expm1(g * x) / g if g else x
    if h:
        core = core * np.exp(0.5 * h * x * x)
    if not (g or h):
        return core
    mean, var = tukey_gh_moments(g, h) if moments is None else moments
    return (core - mean) / math.sqrt(var)


class _Shapes:
    """The g-and-h shapes of B obstacles, applied to one draw x: Σ_b s_b T_b(x)."""

    def __init__(self, skew, tail):
        self.skew = [float(g) for g in skew]
        self.tail = [float(h) for h in tail]
        # each shape's (μ, σ²), once, not at every range
        self.moments = [tukey_gh_moments(g, h) if (g or h) else None for g, h in zip(self.skew, self.tail)]

    def combine(self, parts, x: float) -> float:
        """Σ_b parts[b] · T_b(x), parts (B,) m (σ_r of each obstacle on this segment)."""
        total = 0.0
        for b, s in enumerate(parts):
            if s > 0.0:
                total += s * float(tukey_gh(x, self.skew[b], self.tail[b], self.moments[b]))
        return total


def tukey_gh_moments(g: float, h: float) -> tuple[float, float]:
    """(E[T], Var[T]) of the uncentred g-and-h variable for x ~ N(0, 1), from
    E[e^{a x + c x²}] = (1 − 2c)^{−1/2} exp(a² / (2(1 − 2c))): finite for 0 <= h < 1/2."""
    if not 0.0 <= h < 0.5:
        raise ValueError(f"the g-and-h variance is finite for 0 <= h < 0.5, got h = {h}")
    if not g:
        return 0.0, (1.0 - 2.0 * h) ** -1.5
    k1, k2 = 1.0 - h, 1.0 - 2.0 * h
    mean = (math.exp(g * g / (2 * k1)) - 1.0) / (g * math.sqrt(k1))
    second = (math.exp(2 * g * g / k2) - 2.0 * math.exp(g * g / (2 * k2)) + 1.0) / (g * g * math.sqrt(k2))
    return mean, second - mean * mean


def loss_transitions(drop_probability: float, burst_length: float) -> tuple[float, float]:
    """(P(good → lost), P(lost → good)) of the Gilbert–Elliott loss chain whose stationary loss
    share is ``drop_probability`` (< 1) and whose mean burst length is ``burst_length`` (>= 1):
    P(lost → good) = 1/burst, and π_lost = p_gl / (p_gl + p_lg) solved for p_gl."""
    p_lg = 1.0 / burst_length
    p_gl = drop_probability * p_lg / (1.0 - drop_probability) if drop_probability > 0 else 0.0
    return min(p_gl, 1.0), p_lg


def uwb_enabled(config) -> bool:
    """Whether any random or per-range part of the UWB model (``UwbErrorConfig``) is on."""
    return bool(config.offset_range is not None or config.los_excess_mean > 0 or config.outlier_rate > 0
                or config.orientation_amplitude > 0 or config.drop_probability > 0)


def imu_enabled(config) -> bool:
    """Whether any bias or filter part of the IMU model (``ImuErrorConfig``) is on."""
    return bool(config.accel_bias_std > 0 or config.gyro_bias_std > 0 or config.accel_bias_walk > 0
                or config.gyro_bias_walk > 0 or config.lowpass_cutoff > 0)


def los_noise_std(sensors) -> float:
    """Std (m) of the line-of-sight range noise: √(σ_uwb² + τ²) (Gaussian + exponential excess)."""
    return math.hypot(sensors.uwb_noise, sensors.uwb.los_excess_mean)


class UwbErrors:
    """The per-range realistic UWB error of one flight (see module doc); explicit state per
    anchor: the OU value ``nlos_state`` (A,), the tag position at its last range, the loss chain.

    config: sim.scenario.UwbErrorConfig. anchor_positions (A, 3) m. obstacles: sim.scenario.
    Obstacles (the shape of each one's non-repeatable error). rng: numpy Generator. noise: False
    turns the random per-range parts off (the thesis's deterministic runs); the drawn offsets
    and the orientation bias stay.
    """

    def __init__(self, config, anchor_positions, obstacles, rng, noise: bool = True):
        self.config = c = config
        self._shapes = _Shapes(obstacles.random_skew, obstacles.random_tail)
        self.anchors = np.asarray(anchor_positions, dtype=np.float64)
        A = self.anchors.shape[0]
        self.rng = rng
        self.noise = bool(noise)
        if c.offset_range is not None:
            lo, hi = c.offset_range
            self.offsets = rng.uniform(lo, hi, A)
        else:
            self.offsets = np.zeros(A)
        self.nlos_state = rng.standard_normal(A)
        self._last_position = [None] * A
        self._ell = float(c.nlos_correlation_length)
        self._axis = np.asarray(c.orientation_axis, dtype=np.float64)
        self._p_lose, self._p_recover = loss_transitions(c.drop_probability, c.drop_burst_length)
        self._losing = False

    def dropped(self) -> bool:
        """Advance the loss chain by one range; True if this range is lost."""
        if not (self.noise and self._p_lose > 0):
            return False
        u = self.rng.random()
        self._losing = (u >= self._p_recover) if self._losing else (u < self._p_lose)
        return self._losing

    def error(self, anchor: int, position, rotation, random_parts) -> float:
        """The realistic part of one range error (m): offset + excess + non-repeatable NLOS +
        outlier + orientation, for the tag at ``position`` (3,) m with attitude ``rotation`` (3, 3)
        body → world (None without the orientation bias), and ``random_parts`` (B,) m, σ_r of each
        obstacle on the segment (random_per_m[b] · L_b; None: none)."""
        c = self.config
        err = float(self.offsets[anchor])
        if self.noise:
            rng = self.rng
            last = self._last_position[anchor]
            if last is not None:  # advance the anchor's OU process by the distance travelled
                step = float(np.linalg.norm(position - last))
                rho = math.exp(-step / self._ell)
                self.nlos_state[anchor] = rho * self.nlos_state[anchor] + math.sqrt(1.0 - rho * rho) * rng.standard_normal()
            self._last_position[anchor] = np.array(position, dtype=np.float64)
            if random_parts is not None:
                err += self._shapes.combine(random_parts, float(self.nlos_state[anchor]))
            if c.los_excess_mean > 0.0:
                err += rng.exponential(c.los_excess_mean)
            if c.outlier_rate > 0.0 and rng.random() < c.outlier_rate:
                size = rng.exponential(c.outlier_scale)
                err += -size if rng.random() < c.outlier_negative_share else size
        if c.orientation_amplitude > 0.0:
            d = self.anchors[anchor] - position
            d_body = rotation.T @ d
            err += c.orientation_amplitude * float(self._axis @ d_body) / float(np.sqrt(d @ d))
        return err


class ImuErrors:
    """Turn-on biases, bias random walks and the low-pass of the IMU (see module doc).

    config: sim.scenario.ImuErrorConfig. imu_rate Hz. rng: numpy Generator. Explicit state:
    ``accel_bias`` (3,) m/s², ``gyro_bias`` (3,) rad/s, the filter state.
    """

    def __init__(self, config, imu_rate: float, rng):
        self.config = c = config
        self.rng = rng
        self.accel_bias = c.accel_bias_std * rng.standard_normal(3)
        self.gyro_bias = c.gyro_bias_std * rng.standard_normal(3)
        self._walk = c.accel_bias_walk > 0 or c.gyro_bias_walk > 0
        if c.lowpass_cutoff > 0:
            alpha = 1.0 - math.exp(-2.0 * math.pi * c.lowpass_cutoff / imu_rate)
            self._b, self._a = np.array([alpha]), np.array([1.0, alpha - 1.0])
            self._zi_unit = lfilter_zi(self._b, self._a)  # (1,) state for a unit steady input
        else:
            self._b = None
        self._zi = None

    def apply(self, accel, gyro, period: float):
        """The measured IMU samples over one control period of ``period`` s: ``accel`` (n, 3) m/s²
        and ``gyro`` (n, 3) rad/s (true + white noise) plus the biases, then low-passed."""
        c = self.config
        if self._walk:
            root = math.sqrt(period)
            self.accel_bias = self.accel_bias + c.accel_bias_walk * root * self.rng.standard_normal(3)
            self.gyro_bias = self.gyro_bias + c.gyro_bias_walk * root * self.rng.standard_normal(3)
        x = np.hstack([accel + self.accel_bias, gyro + self.gyro_bias])  # (n, 6)
        if self._b is not None:
            if self._zi is None:  # start at steady state on the first sample
                self._zi = self._zi_unit[:, None] * x[0][None, :]
            x, self._zi = lfilter(self._b, self._a, x, axis=0, zi=self._zi)
        return x[:, :3], x[:, 3:]
