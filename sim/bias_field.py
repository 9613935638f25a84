"""The simulated range bias: the obstacle field and the thesis's along-path profiles.

* ``field`` (the thesis's "real" simulation, 4-1-2): bias and extra noise from the anchor–tag
  segment's length inside each obstacle (``uwb_ibe.sim.nlos``), so they vary along and across the path.
* ``match``: the field's mean bias sampled along the reference path and fitted by a truncated
  Fourier series with N_b = 11 (2-12), evaluated at the vehicle's true η.
* ``mismatch``: the same fitted by a periodic piece-wise linear profile with N_b = 100 (2-10).

In ``match``/``mismatch`` the extra NLOS noise std is the field's along-path std interpolated in η.
The antenna offset of each anchor adds a constant to every range in all modes.

``true_profiles`` gives the along-path truth that the ``oracle`` framework hands the estimator: the
mean range error (bias + antenna offset) and its variance, fitted piece-wise linear with N_b = 50;
per anchor, also for TDOA, where the vehicle takes a difference's b_B − b_A and σ²_B + σ²_A.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from uwb_ibe.protocol.bias import BiasProfiles, Fourier, PiecewiseLinear, fit_least_squares, profile_mean_and_variance
from uwb_ibe.sim.nlos import LOS_TOLERANCE, line_of_sight, nlos_bias_and_std, segment_length_in_boxes, segment_lengths_one, field_bias_and_std_one

__all__ = ["AlongPathProfile", "along_path_profile", "BiasField", "FieldTables", "range_terms", "true_profiles",
           "true_range_error_profile"]


class FieldTables(NamedTuple):
    """The bias field as the compiled kernels take it (``BiasField.compiled_tables``; ``range_terms``):
    anchors (A, 3) m; the boxes lower, upper (B, 3) m and their bias, noise and random std per
    metre kb, kn, kr (B,); offsets (A,) m, the antenna offsets; has_random: the non-repeatable
    NLOS error is on; along_path: ``match``/``mismatch`` (the fitted profile at the true η
    instead of the boxes), with length L m and the profile's theta (A, 2, N_b), kind, scale,
    omega, std (A, S) m, los (A, S) of ``along_path_terms`` (empty in field mode)."""

    anchors: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    kb: np.ndarray
    kn: np.ndarray
    kr: np.ndarray
    offsets: np.ndarray
    has_random: bool
    along_path: bool
    length: float
    theta: np.ndarray
    kind: int
    scale: float
    omega: np.ndarray
    std: np.ndarray
    los: np.ndarray


class AlongPathProfile:
    """Field bias and extra std on the reference path: eta (S,) m, bias (A, S) m, std (A, S) m,
    los (A, S) bool, random (A, S) m: the std σ_r of the non-repeatable NLOS error
    (``uwb_ibe.sim.sensor_errors``; zeros without ``random_per_m``)."""

    def __init__(self, eta, bias, std, los, random=None):
        self.eta, self.bias, self.std, self.los = eta, bias, std, los
        self.random = np.zeros_like(bias) if random is None else random


def along_path_profile(scenario, path, n_samples: int = 2000) -> AlongPathProfile:
    """Sample the obstacle field on the path at n_samples uniform η (without antenna offsets)."""
    eta = np.arange(n_samples) * (path.length / n_samples)
    pts = path.position(eta)
    obs = scenario.obstacles
    A = scenario.n_anchors
    bias = np.empty((A, n_samples))
    std = np.empty((A, n_samples))
    random = np.zeros((A, n_samples))
    los = np.empty((A, n_samples), dtype=bool)
    for a in range(A):
        anchor = scenario.anchor_positions[a]
        bias[a], std[a] = nlos_bias_and_std(anchor, pts, obs.lower, obs.upper, obs.bias_per_m, obs.noise_per_m)
        los[a] = line_of_sight(anchor, pts, obs.lower, obs.upper)
        if np.any(obs.random_per_m):
            random[a] = segment_length_in_boxes(anchor, pts, obs.lower, obs.upper) @ obs.random_per_m
    return AlongPathProfile(eta, bias, std, los, random)


class BiasField:
    """Range bias and extra noise std of one measurement, in the scenario's bias mode.

    ``bias_and_std(anchor, position, eta)`` → (bias m, std m, los bool); ``eta`` is the true path
    variable of ``position`` (used by ``match``/``mismatch`` only). ``terms`` adds σ_r, the std of
    the non-repeatable NLOS error; ``move_obstacle`` shifts a box (an environment change).
    """

    def __init__(self, scenario, path):
        self.mode = scenario.bias_mode
        self.anchors = scenario.anchor_positions
        self.offsets = scenario.antenna_offsets
        obs = scenario.obstacles
        self._lower = np.ascontiguousarray(np.asarray(obs.lower, dtype=np.float64).reshape(-1, 3))
        self._upper = np.ascontiguousarray(np.asarray(obs.upper, dtype=np.float64).reshape(-1, 3))
        self._kb, self._kn, self._kr = (np.ascontiguousarray(obs.bias_per_m, dtype=np.float64),
                                        np.ascontiguousarray(obs.noise_per_m, dtype=np.float64),
                                        np.ascontiguousarray(obs.random_per_m, dtype=np.float64))
        self.anchors = np.ascontiguousarray(self.anchors, dtype=np.float64)
        self.has_random = bool(np.any(self._kr))
        self._offset_list = [float(x) for x in np.asarray(self.offsets, dtype=np.float64)]
        self._path_length = path.length
        self._tables = None  # compiled_tables, built on first use
        if self.mode != "field":
            prof = along_path_profile(scenario, path)
            self._profile = prof
            if self.mode == "match":
                self._param = Fourier(11, path.length)
            else:
                self._param = PiecewiseLinear(100, path.length)
            self._theta = np.stack([fit_least_squares(self._param, prof.eta, prof.bias[a])
                                    for a in range(scenario.n_anchors)])
            kind, scale, omega = self._param.compiled_terms()
            # the arguments of ``along_path_terms``: θ rows (A, 2, N_b) (the mean, and zeros),
            # the parametrization's kind, scale and frequencies, the field's std and LOS samples
            fourier = self.mode == "match"
            self.profile_tables = (
                np.ascontiguousarray(np.stack([self._theta, np.zeros_like(self._theta)], axis=1)),
                kind, 0.0 if fourier else float(scale),
                np.ascontiguousarray(omega if fourier else np.zeros(0), dtype=np.float64),
                np.ascontiguousarray(prof.std, dtype=np.float64), np.ascontiguousarray(prof.los, dtype=np.bool_),
                float(path.length))

    def move_obstacle(self, index: int, move_by) -> None:
        """Shift box ``index`` by ``move_by`` (3,) m (field mode)."""
        if self.mode != "field":
            raise ValueError(f"obstacles can move only in the field bias mode, not {self.mode}")
        lower, upper = self._lower.copy(), self._upper.copy()
        lower[index] += move_by
        upper[index] += move_by
        self._lower, self._upper = lower, upper
        self._tables = None

    def compiled_tables(self) -> FieldTables:
        """The field as the compiled kernels take it (``FieldTables``, never written; rebuilt
        after ``move_obstacle``)."""
        if self._tables is None:
            along = self.mode != "field"
            theta, kind, scale, omega, std, los, _ = self.profile_tables if along else _NO_PROFILE
            self._tables = FieldTables(self.anchors, self._lower, self._upper, self._kb, self._kn, self._kr,
                                       np.asarray(self._offset_list, dtype=np.float64), self.has_random, along,
                                       float(self._path_length), theta, kind, scale, omega, std, los)
        return self._tables

    def terms(self, anchor: int, position, eta: float):
        """(bias m, std m, random parts, los bool) for anchor index ``anchor`` at true ``position``
        (3,) m: the random parts are None, or (B,) m, σ_b = random_per_m[b] · L_b, the std of the
        non-repeatable NLOS error through each box (field mode only: the scenario rejects
        random_per_m in the others)."""
        if not self.has_random:
            bias, std, los = self.bias_and_std(anchor, position, eta)
            return bias, std, None, los
        parts = np.empty(self._lower.shape[0])
        bias, std, los = field_terms_one(self.anchors[anchor], np.asarray(position, dtype=np.float64), self._lower,
                                         self._upper, self._kb, self._kn, self._kr, parts)
        return bias + float(self.offsets[anchor]), std, parts, los

    def bias_and_std(self, anchor: int, position, eta: float):
        """(bias, std, los) for anchor index ``anchor`` at true ``position`` (3,) m, true η m."""
        if self.mode == "field":
            bias, std = field_bias_and_std_one(self.anchors[anchor], position, self._lower, self._upper,
                                               self._kb, self._kn)
            los = std == 0.0 and bias == 0.0
        else:
            bias, std, los = along_path_terms(*self.profile_tables, int(anchor), float(eta))
        return bias + self._offset_list[anchor], std, los


_NO_PROFILE = (np.zeros((0, 2, 0)), -1, 0.0, np.zeros(0), np.zeros((0, 0)), np.zeros((0, 0), dtype=np.bool_), 0.0)


@njit(cache=True, inline="always")
def range_terms(field, anchor, position, eta, parts):
    """``BiasField.terms`` compiled: (bias m with the antenna offset, std m, line of sight) of
    anchor index ``anchor`` for the tag at position (3,) m, true η m (along the path only);
    field: ``FieldTables``; parts (B,) ← σ_b m of each box where the random NLOS error is on."""
    # the fields taken out first and the tuples not read again (see uwb_ibe.sim.world.world_period)
    along_path, has_random = field.along_path, field.has_random
    start, offset = field.anchors[anchor], field.offsets[anchor]
    lower, upper, kb, kn, kr = field.lower, field.upper, field.kb, field.kn, field.kr
    theta, kind, scale, omega, std_table, los_table, length = (field.theta, field.kind, field.scale, field.omega,
                                                               field.std, field.los, field.length)
    if along_path:
        bias, std, los = along_path_terms(theta, kind, scale, omega, std_table, los_table, length, anchor, eta)
    elif has_random:
        bias, std, los = field_terms_one(start, position, lower, upper, kb, kn, kr, parts)
    else:
        bias, std = field_bias_and_std_one(start, position, lower, upper, kb, kn)
        los = std == 0.0 and bias == 0.0
    return bias + offset, std, los


@njit(cache=True)
def field_terms_one(start, end, lower, upper, bias_per_m, noise_per_m, random_per_m, parts):
    """``BiasField.terms`` of one segment start (3,) → end (3,) m in field mode with random
    NLOS error: (bias m, std m, line of sight) from the lengths L_b in the boxes (B, 3)
    (``segment_lengths_one``), and parts (B,) ← σ_b = random_per_m[b] · L_b (compiled)."""
    L = np.empty(lower.shape[0])
    segment_lengths_one(start, end, lower, upper, L)
    bias = 0.0
    std = 0.0
    los = True
    for b in range(L.shape[0]):
        bias += L[b] * bias_per_m[b]
        std += L[b] * noise_per_m[b]
        parts[b] = L[b] * random_per_m[b]
        if L[b] >= LOS_TOLERANCE:
            los = False
    return bias, std, los


@njit(cache=True)
def along_path_terms(theta, kind, scale, omega, std, los, length, anchor, eta):
    """(bias m, std m, los) of ``match``/``mismatch`` at the true η (m): the fitted profile
    (2-12)/(2-10) of θ rows theta (A, 2, N_b) (``uwb_ibe.protocol.bias.profile_mean_and_variance``, kind
    1 Fourier with frequencies omega, 0 piece-wise linear with scale), the field's std (A, S) m
    linearly interpolated between its S samples spaced L/S (periodic), and its line of sight
    (A, S) at the sample η falls in. Compiled: the simulator asks at every range."""
    e = eta % length
    one = np.empty(1)
    one[0] = e
    mean, var = np.empty(1), np.empty(1)
    profile_mean_and_variance(kind, theta[anchor], one, length, scale, omega, -np.inf, mean, var)
    n = std.shape[1]
    x = e * n / length
    j = min(int(x), n - 1)
    w = x - j
    s = std[anchor, j] * (1.0 - w) + std[anchor, (j + 1) % n] * w
    return mean[0], s, los[anchor, int(e / length * n) % n]


def true_profiles(scenario, path, n_basis: int = 50, offsets=None) -> BiasProfiles:
    """The along-path truth as piece-wise linear profiles (the ``oracle`` framework's θ).

    Mean: the field's bias + the constant offset of each anchor (``offsets`` (A,) m, default the
    scenario's ``antenna_offset``; a flight passes ``World.range_offsets``, which adds the drawn
    ones) + the mean τ of the exponential excess. Variance: the extra NLOS variance std² + the
    non-repeatable NLOS variance σ_r² + the excess's τ² (the LOS noise Σuwb is the
    estimator's own and is not included). Outliers and the orientation bias are not in it.
    """
    prof = along_path_profile(scenario, path)
    param = PiecewiseLinear(n_basis, path.length)
    A = scenario.n_anchors
    offsets = scenario.antenna_offsets if offsets is None else np.asarray(offsets, dtype=np.float64)
    uwb = scenario.sensors.uwb
    tau = uwb.los_excess_mean
    mean_field = prof.bias + (offsets[:, None] + tau if tau else offsets[:, None])
    var_field = prof.std ** 2
    if np.any(prof.random) or tau:
        var_field = var_field + prof.random ** 2 + tau ** 2
    mean = np.stack([fit_least_squares(param, prof.eta, mean_field[a]) for a in range(A)])
    var = np.stack([fit_least_squares(param, prof.eta, var_field[a]) for a in range(A)])
    return BiasProfiles(param, mean, np.maximum(var, 0.0), variance_floor=0.0)


def true_range_error_profile(scenario, path, n_samples: int = 1000):
    """(eta (S,), mean (A, S), std (A, S)) of the range error on the path: bias + antenna offset,
    and the total noise std √(σ_uwb² + σ_nlos²) (for plots against learned profiles)."""
    prof = along_path_profile(scenario, path, n_samples)
    mean = prof.bias + scenario.antenna_offsets[:, None]
    std = np.sqrt(scenario.sensors.uwb_noise ** 2 + prof.std ** 2)
    return prof.eta, mean, std
