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
from typing import NamedTuple

import numpy as np
from numba import njit
from scipy.signal import lfilter_zi

__all__ = ["tukey_gh", "tukey_gh_moments", "loss_transitions", "UwbErrors", "ImuErrors", "uwb_enabled",
           "imu_enabled", "los_noise_std", "UwbModel", "ImuModel", "NO_UWB_MODEL", "NO_IMU_MODEL", "NO_RNG", "realistic_range_error",
           "imu_errors_apply", "loss_step"]


class UwbModel(NamedTuple):
    """One flight's UWB error model as the compiled kernels take it (``UwbErrors.state_arrays``;
    its generator goes beside it: a generator inside a tuple costs numba's dispatch ~100 µs): noise (the random per-range parts on); losing (1,) bool, the loss chain's
    state; constants (6,) = ``UwbErrors.constants``; loss (2,) = ``loss_transitions``; offsets
    (A,) m; nlos_state (A,) the OU values; last_position (A, 3) m and has_last (A,) the tag at
    each anchor's last range; shapes (B, 4) [g, h, μ, σ] of each obstacle's g-and-h; axis (3,)
    the antenna axis (body); anchors (A, 3) m. The arrays are the model's own, updated in place."""

    noise: bool
    losing: np.ndarray
    constants: np.ndarray
    loss: np.ndarray
    offsets: np.ndarray
    nlos_state: np.ndarray
    last_position: np.ndarray
    has_last: np.ndarray
    shapes: np.ndarray
    axis: np.ndarray
    anchors: np.ndarray


class ImuModel(NamedTuple):
    """The IMU error model as ``imu_errors_apply`` takes it (``ImuErrors.state_arrays``; its
    generator goes beside it): walk, lowpass: whether the biases walk and the outputs are low-passed; constants
    (5,) = ``ImuErrors.constants``; biases (6,) [accelerometer m/s², gyro rad/s]; filter_state
    (6,) and filter_started (1,) the low-pass's state. Updated in place."""

    walk: bool
    lowpass: bool
    constants: np.ndarray
    biases: np.ndarray
    filter_state: np.ndarray
    filter_started: np.ndarray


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
        #: (B, 4) rows [g, h, μ, σ] for ``combine_shapes`` (μ = 0, σ = 1 where g = h = 0)
        self.table = np.array([[g, h, *((m[0], math.sqrt(m[1])) if m is not None else (0.0, 1.0))]
                               for g, h, m in zip(self.skew, self.tail, self.moments)], dtype=np.float64).reshape(-1, 4)

    def combine(self, parts, x: float) -> float:
        """Σ_b parts[b] · T_b(x), parts (B,) m (σ_r of each obstacle on this segment)."""
        return combine_shapes(self.table, np.asarray(parts, dtype=np.float64), float(x))


@njit(cache=True)
def tukey_gh_one(x, g, h, mean, std):
    """``tukey_gh`` of one draw x on scalars, with the shape's (μ, σ) given (compiled)."""
    core = math.expm1(g * x) / g if g != 0.0 else x
    if h != 0.0:
        core = core * math.exp(0.5 * h * x * x)
    if g == 0.0 and h == 0.0:
        return core
    return (core - mean) / std


@njit(cache=True)
def combine_shapes(table, parts, x):
    """Σ_b parts[b] · T_b(x) over the obstacles with parts[b] > 0; table (B, 4) [g, h, μ, σ]."""
    total = 0.0
    for b in range(parts.shape[0]):
        if parts[b] > 0.0:
            total += parts[b] * tukey_gh_one(x, table[b, 0], table[b, 1], table[b, 2], table[b, 3])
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

    config: uwb_ibe.sim.scenario.UwbErrorConfig. anchor_positions (A, 3) m. obstacles:
    uwb_ibe.sim.scenario_model.Obstacles (the shape of each one's non-repeatable error). rng: numpy
    Generator. noise: False turns the random per-range parts off (the thesis's deterministic
    runs); the drawn offsets and the orientation bias stay.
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
        #: the tag position at each anchor's last range (A, 3) m, and whether it had one
        self.last_position = np.zeros((A, 3))
        self.has_last = np.zeros(A, dtype=np.bool_)
        self._axis = np.asarray(c.orientation_axis, dtype=np.float64)
        self._p_lose, self._p_recover = loss_transitions(c.drop_probability, c.drop_burst_length)
        self._losing = np.zeros(1, dtype=np.bool_)
        #: the scalars of ``realistic_range_error``: [ℓ m, τ m, outlier rate, outlier scale m,
        #: outlier negative share, orientation amplitude m]
        self.constants = np.array([c.nlos_correlation_length, c.los_excess_mean, c.outlier_rate, c.outlier_scale,
                                   c.outlier_negative_share, c.orientation_amplitude], dtype=np.float64)
        self._model = UwbModel(self.noise, self._losing, self.constants,
                               np.array([self._p_lose, self._p_recover], dtype=np.float64), self.offsets,
                               self.nlos_state, self.last_position, self.has_last,
                               np.ascontiguousarray(self._shapes.table), self._axis, np.ascontiguousarray(self.anchors))

    def state_arrays(self) -> UwbModel:
        """The model as the compiled kernels take it (``UwbModel``): this object's own arrays,
        updated in place by them (nothing to load back)."""
        return self._model

    @property
    def losing(self) -> bool:
        """Whether the loss chain is in its lost state."""
        return bool(self._losing[0])

    @losing.setter
    def losing(self, value: bool) -> None:
        self._losing[0] = bool(value)

    @property
    def loss_transitions(self) -> tuple[float, float]:
        """(P(good → lost), P(lost → good)) of the loss chain."""
        return self._p_lose, self._p_recover

    def dropped(self) -> bool:
        """Advance the loss chain by one range; True if this range is lost."""
        if not (self.noise and self._p_lose > 0):
            return False
        self.losing = loss_step(self.rng, self.losing, self._p_lose, self._p_recover)
        return self.losing

    def error(self, anchor: int, position, rotation, random_parts) -> float:
        """The realistic part of one range error (m): offset + excess + non-repeatable NLOS +
        outlier + orientation, for the tag at ``position`` (3,) m with attitude ``rotation`` (3, 3)
        body → world (None without the orientation bias), and ``random_parts`` (B,) m, σ_r of each
        obstacle on the segment (random_per_m[b] · L_b; None: none). Compiled:
        ``realistic_range_error``."""
        m = self._model
        return _range_error_of_arrays(self.rng, int(anchor), np.asarray(position, dtype=np.float64),
                                      _NO_ROTATION if rotation is None else np.ascontiguousarray(rotation, dtype=np.float64),
                                      _NO_PARTS if random_parts is None else np.asarray(random_parts, dtype=np.float64),
                                      random_parts is not None, m.noise, m.losing, m.constants, m.loss, m.offsets,
                                      m.nlos_state, m.last_position, m.has_last, (m.shapes, m.axis, m.anchors))


_NO_ROTATION = np.eye(3)
_NO_PARTS = np.zeros(0)


@njit(cache=True)
def loss_step(rng, losing, p_lose, p_recover):
    """One step of the Gilbert–Elliott chain from ``losing`` with one uniform draw of rng:
    whether the next range is lost."""
    u = rng.random()
    return (u >= p_recover) if losing else (u < p_lose)


@njit(cache=True)
def _range_error_of_arrays(rng, anchor, position, rotation, parts, has_parts, noise, losing, constants, loss, offsets,
                           nlos_state, last_position, has_last, tables):
    """``realistic_range_error`` of the model's fields given one by one (numba's dispatch types a
    NamedTuple argument in Python, tens of µs a call: ``UwbErrors.error`` is called per range)."""
    shapes, axis, anchors = tables
    return realistic_range_error(rng, UwbModel(noise, losing, constants, loss, offsets, nlos_state, last_position,
                                               has_last, shapes, axis, anchors), anchor, position, rotation, parts,
                                 has_parts)


@njit(cache=True)
def realistic_range_error(rng, model, anchor, position, rotation, parts, has_parts):
    """``UwbErrors.error`` (compiled; the simulator's world kernel calls it too) of the tag at
    position (3,) m: the offset, then (noise) the anchor's OU value advanced by the distance
    travelled since its last range with one normal of rng (the model's generator), its g-and-h shapes
    over ``parts`` (B,) m (has_parts), the exponential excess, the outlier (its uniform draws and
    size), then the orientation bias A_o · (u · Rᵀd)/‖d‖ with rotation (3, 3) body → world.
    model: ``UwbModel`` (its OU values and last positions updated in place). Returns m."""
    noise, constants, offsets = model.noise, model.constants, model.offsets
    nlos_state, last_position, has_last = model.nlos_state, model.last_position, model.has_last
    shapes, axis, anchors = model.shapes, model.axis, model.anchors
    px, py, pz = position[0], position[1], position[2]
    ell, excess, outlier_rate, outlier_scale, negative_share, amplitude = (
        constants[0], constants[1], constants[2], constants[3], constants[4], constants[5])
    err = offsets[anchor]
    if noise:
        if has_last[anchor]:
            dx, dy, dz = px - last_position[anchor, 0], py - last_position[anchor, 1], pz - last_position[anchor, 2]
            rho = math.exp(-math.sqrt(dx * dx + dy * dy + dz * dz) / ell)
            nlos_state[anchor] = rho * nlos_state[anchor] + math.sqrt(1.0 - rho * rho) * rng.standard_normal()
        last_position[anchor, 0], last_position[anchor, 1], last_position[anchor, 2] = px, py, pz
        has_last[anchor] = True
        if has_parts:
            err += combine_shapes(shapes, parts, nlos_state[anchor])
        if excess > 0.0:
            err += rng.exponential(excess)
        if outlier_rate > 0.0 and rng.random() < outlier_rate:
            size = rng.exponential(outlier_scale)
            err += -size if rng.random() < negative_share else size
    if amplitude > 0.0:
        d0, d1, d2 = anchors[anchor, 0] - px, anchors[anchor, 1] - py, anchors[anchor, 2] - pz
        along = 0.0
        for j in range(3):
            along += axis[j] * (rotation[0, j] * d0 + rotation[1, j] * d1 + rotation[2, j] * d2)
        err += amplitude * along / math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    return err


class ImuErrors:
    """Turn-on biases, bias random walks and the low-pass of the IMU (see module doc).

    config: uwb_ibe.sim.scenario.ImuErrorConfig. imu_rate Hz. rng: numpy Generator. Explicit state:
    ``accel_bias`` (3,) m/s², ``gyro_bias`` (3,) rad/s, the filter state.
    """

    def __init__(self, config, imu_rate: float, rng):
        self.config = c = config
        self.rng = rng
        self.accel_bias = c.accel_bias_std * rng.standard_normal(3)
        self.gyro_bias = c.gyro_bias_std * rng.standard_normal(3)
        self._walk = c.accel_bias_walk > 0 or c.gyro_bias_walk > 0
        #: [accel walk, gyro walk, low-pass b₀, a₁, its unit steady state] (``imu_errors_apply``)
        self.constants = np.zeros(5)
        self.constants[0], self.constants[1] = c.accel_bias_walk, c.gyro_bias_walk
        self.lowpass = c.lowpass_cutoff > 0
        if self.lowpass:  # the first-order filter y_k = b₀ x_k − a₁ y_{k−1} (scipy's lfilter form)
            alpha = 1.0 - math.exp(-2.0 * math.pi * c.lowpass_cutoff / imu_rate)
            b, a = np.array([alpha]), np.array([1.0, alpha - 1.0])
            self.constants[2], self.constants[3] = alpha, alpha - 1.0
            self.constants[4] = float(lfilter_zi(b, a)[0])  # the state for a unit steady input
        #: the filter state (6,) of (accel, gyro), and whether it is started (steady state on the first sample)
        self.filter_state = np.zeros(6)
        self.filter_started = np.zeros(1, dtype=np.bool_)

    def state_arrays(self) -> ImuModel:
        """The model as ``imu_errors_apply`` takes it (``ImuModel``), with a fresh copy of the
        biases (``load_state_arrays`` takes them back; the filter's arrays are this object's own)."""
        return ImuModel(self._walk, self.lowpass, self.constants,
                        np.concatenate([self.accel_bias, self.gyro_bias]), self.filter_state, self.filter_started)

    def load_state_arrays(self, model: ImuModel) -> None:
        """Take back the biases of ``state_arrays`` after the kernels have advanced them."""
        self.accel_bias, self.gyro_bias = model.biases[:3].copy(), model.biases[3:].copy()

    @property
    def walk(self) -> bool:
        return self._walk

    def apply(self, accel, gyro, period: float):
        """The measured IMU samples over one control period of ``period`` s: ``accel`` (n, 3) m/s²
        and ``gyro`` (n, 3) rad/s (true + white noise) plus the biases, then low-passed
        (compiled: ``imu_errors_apply``)."""
        accel_out, gyro_out = np.empty_like(accel), np.empty_like(gyro)
        biases = np.concatenate([self.accel_bias, self.gyro_bias])
        _imu_errors_of_arrays(self.rng, self._walk, self.lowpass, self.constants, float(period), biases,
                              self.filter_state, self.filter_started, np.ascontiguousarray(accel, dtype=np.float64),
                              np.ascontiguousarray(gyro, dtype=np.float64), accel_out, gyro_out)
        self.accel_bias, self.gyro_bias = biases[:3], biases[3:]
        return accel_out, gyro_out


@njit(cache=True)
def _imu_errors_of_arrays(rng, walk, lowpass, constants, period, biases, filter_state, filter_started, accel, gyro,
                          accel_out, gyro_out):
    """``imu_errors_apply`` of the model's fields given one by one (numba's dispatch types a
    NamedTuple argument in Python, tens of µs a call: ``ImuErrors.apply`` is called per period)."""
    imu_errors_apply(rng, ImuModel(walk, lowpass, constants, biases, filter_state, filter_started), period, accel,
                     gyro, accel_out, gyro_out)


@njit(cache=True)
def imu_errors_apply(rng, model, period, accel, gyro, accel_out, gyro_out):
    """``ImuErrors.apply`` (compiled; the simulator's world kernel calls it too): the bias
    random walks (3 normals of rng, the model's generator, for the accelerometer, then 3 for the gyro,
    scaled by walk·√period s), the biases added to accel, gyro (n, 3), then the low-pass from its
    state (started at the first sample's steady state); model: ``ImuModel``, updated in place;
    the samples into accel_out, gyro_out (n, 3)."""
    walk, lowpass, constants = model.walk, model.lowpass, model.constants
    biases, filter_state, filter_started = model.biases, model.filter_state, model.filter_started
    if walk:
        root = math.sqrt(period)
        for c in range(3):
            biases[c] = biases[c] + constants[0] * root * rng.standard_normal()
        for c in range(3):
            biases[3 + c] = biases[3 + c] + constants[1] * root * rng.standard_normal()
    b0, a1, unit = constants[2], constants[3], constants[4]
    for k in range(accel.shape[0]):
        for c in range(6):
            x = accel[k, c] + biases[c] if c < 3 else gyro[k, c - 3] + biases[c]
            if lowpass:
                if not filter_started[0]:
                    for j in range(6):
                        filter_state[j] = unit * (accel[0, j] + biases[j] if j < 3 else gyro[0, j - 3] + biases[j])
                    filter_started[0] = True
                y = filter_state[c] + b0 * x
                filter_state[c] = 0.0 * x - a1 * y
                x = y
            if c < 3:
                accel_out[k, c] = x
            else:
                gyro_out[k, c - 3] = x


#: stands for a model's generator where there is none (never drawn from)
NO_RNG = np.random.default_rng(0)
#: the model of a flight without the realistic UWB errors (never used)
NO_UWB_MODEL = UwbModel(False, np.zeros(1, dtype=np.bool_), np.zeros(6), np.zeros(2), np.zeros(0),
                        np.zeros(0), np.zeros((0, 3)), np.zeros(0, dtype=np.bool_), np.zeros((0, 4)), np.zeros(3),
                        np.zeros((0, 3)))
#: the model of a flight without the IMU errors (never applied)
NO_IMU_MODEL = ImuModel(False, False, np.zeros(5), np.zeros(6), np.zeros(6), np.zeros(1, dtype=np.bool_))
