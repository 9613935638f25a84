"""The simulated range bias: the obstacle field and the thesis's along-path profiles.

* ``field`` (the thesis's "real" simulation, 4-1-2): bias and extra noise from the anchor–tag
  segment's length inside each obstacle (``sim.nlos``), so they vary along and across the path.
* ``match``: the field's mean bias sampled along the reference path and fitted by a truncated
  Fourier series with N_b = 11 (2-12), evaluated at the vehicle's true η.
* ``mismatch``: the same fitted by a periodic piece-wise linear profile with N_b = 100 (2-10).

In ``match``/``mismatch`` the extra NLOS noise std is the field's along-path std interpolated in η.
The antenna offset of each anchor adds a constant to every range in all modes.

``true_profiles`` gives the along-path truth that the ``oracle`` framework hands the estimator: the
mean range error (bias + antenna offset) and its variance, fitted piece-wise linear with N_b = 50.
"""
from __future__ import annotations

import numpy as np

from protocol.bias import BiasProfiles, Fourier, PiecewiseLinear, fit_least_squares
from sim.nlos import line_of_sight, nlos_bias_and_std

__all__ = ["AlongPathProfile", "along_path_profile", "BiasField", "true_profiles", "true_range_error_profile"]


class AlongPathProfile:
    """Field bias and extra std on the reference path: eta (S,) m, bias (A, S) m, std (A, S) m,
    los (A, S) bool."""

    def __init__(self, eta, bias, std, los):
        self.eta, self.bias, self.std, self.los = eta, bias, std, los


def along_path_profile(scenario, path, n_samples: int = 2000) -> AlongPathProfile:
    """Sample the obstacle field on the path at n_samples uniform η (without antenna offsets)."""
    eta = np.arange(n_samples) * (path.length / n_samples)
    pts = path.position(eta)
    obs = scenario.obstacles
    A = scenario.n_anchors
    bias = np.empty((A, n_samples))
    std = np.empty((A, n_samples))
    los = np.empty((A, n_samples), dtype=bool)
    for a in range(A):
        anchor = scenario.anchor_positions[a]
        bias[a], std[a] = nlos_bias_and_std(anchor, pts, obs.lower, obs.upper, obs.bias_per_m, obs.noise_per_m)
        los[a] = line_of_sight(anchor, pts, obs.lower, obs.upper)
    return AlongPathProfile(eta, bias, std, los)


class BiasField:
    """Range bias and extra noise std of one measurement, in the scenario's bias mode.

    ``bias_and_std(anchor, position, eta)`` → (bias m, std m, los bool); ``eta`` is the true path
    variable of ``position`` (used by ``match``/``mismatch`` only).
    """

    def __init__(self, scenario, path):
        self.mode = scenario.bias_mode
        self.anchors = scenario.anchor_positions
        self.offsets = scenario.antenna_offsets
        obs = scenario.obstacles
        self._lower, self._upper = obs.lower, obs.upper
        self._kb, self._kn = obs.bias_per_m, obs.noise_per_m
        self._path_length = path.length
        if self.mode != "field":
            prof = along_path_profile(scenario, path)
            self._profile = prof
            if self.mode == "match":
                self._param = Fourier(11, path.length)
            else:
                self._param = PiecewiseLinear(100, path.length)
            self._theta = np.stack([fit_least_squares(self._param, prof.eta, prof.bias[a])
                                    for a in range(scenario.n_anchors)])

    def bias_and_std(self, anchor: int, position, eta: float):
        """(bias, std, los) for anchor index ``anchor`` at true ``position`` (3,) m, true η m."""
        if self.mode == "field":
            b, s = nlos_bias_and_std(self.anchors[anchor], position, self._lower, self._upper, self._kb, self._kn)
            bias, std = float(b[0]), float(s[0])
            los = std == 0.0 and bias == 0.0
        else:
            e = np.array([eta % self._path_length])
            bias = float(self._param.evaluate(e, self._theta[anchor])[0])
            prof = self._profile
            std = float(np.interp(e[0], prof.eta, prof.std[anchor], period=self._path_length))
            los = bool(prof.los[anchor][int(e[0] / self._path_length * prof.eta.size) % prof.eta.size])
        return bias + float(self.offsets[anchor]), std, los


def true_profiles(scenario, path, n_basis: int = 50) -> BiasProfiles:
    """The along-path truth as piece-wise linear profiles (the ``oracle`` framework's θ).

    Mean: the field's bias + antenna offset along the path. Variance: the extra NLOS variance
    std² (the LOS noise Σuwb is the estimator's own and is not included).
    """
    prof = along_path_profile(scenario, path)
    param = PiecewiseLinear(n_basis, path.length)
    A = scenario.n_anchors
    mean = np.stack([fit_least_squares(param, prof.eta, prof.bias[a] + scenario.antenna_offsets[a]) for a in range(A)])
    var = np.stack([fit_least_squares(param, prof.eta, prof.std[a] ** 2) for a in range(A)])
    return BiasProfiles(param, mean, np.maximum(var, 0.0), variance_floor=0.0)


def true_range_error_profile(scenario, path, n_samples: int = 1000):
    """(eta (S,), mean (A, S), std (A, S)) of the range error on the path: bias + antenna offset,
    and the total noise std √(σ_uwb² + σ_nlos²) (for plots against learned profiles)."""
    prof = along_path_profile(scenario, path, n_samples)
    mean = prof.bias + scenario.antenna_offsets[:, None]
    std = np.sqrt(scenario.sensors.uwb_noise ** 2 + prof.std ** 2)
    return prof.eta, mean, std
