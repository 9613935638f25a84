"""Bias parametrizations shared by vehicle and server (thesis section 2-2-2).

A bias profile along the closed reference path is written in regressor form (2-8)/(2-9),
``y(eta) = h(eta)^T theta`` with ``h(eta) in R^{N_b}``, where ``eta`` is the arc length in
metres (taken modulo the path length ``L``).  Two periodic regressor families are provided:

* :class:`PiecewiseLinear` -- hat functions on ``N_b`` uniformly spaced knots, (2-10)/(2-11)
  adapted to a closed path (the last segment wraps back to knot 0);
* :class:`Fourier` -- the truncated real Fourier series (2-12)/(2-13), ``N_b = 2C + 1``.

:class:`BiasProfiles` holds, per anchor, the parameters of the bias mean and variance (2-7).
Everything is float64; this module depends on numpy (and numba for the vehicle's hot path,
``profile_mean_and_variance``).
"""

from __future__ import annotations

import math
import operator
from typing import NamedTuple

import numpy as np
from numba import njit

__all__ = [
    "PiecewiseLinear",
    "Fourier",
    "make_parametrization",
    "fit_least_squares",
    "BiasProfiles",
    "BiasTables",
    "NO_BIAS_TABLES",
    "KINDS",
]


def _as_eta(eta) -> np.ndarray:
    """Coerce ``eta`` (scalar or (M,), metres) to a float64 array of shape (M,)."""
    eta = np.asarray(eta, dtype=np.float64)
    if eta.ndim == 0:
        return eta.reshape(1)
    if eta.ndim != 1:
        raise ValueError(f"eta must be a scalar or 1-D array (M,), got shape {eta.shape}")
    return eta


def _check_common(n_basis, path_length) -> tuple[int, float]:
    try:
        n = operator.index(n_basis)
    except TypeError:
        raise ValueError(f"n_basis must be an integer, got {n_basis!r}") from None
    length = float(path_length)
    if not np.isfinite(length) or length <= 0.0:
        raise ValueError(f"path_length must be finite and > 0 (metres), got {path_length!r}")
    return n, length


class _Parametrization:
    """Common interface: ``regressors``, ``evaluate``, ``evaluate_at`` (2-8)."""

    kind = ""
    n_basis: int
    path_length: float

    def _check_theta(self, theta) -> np.ndarray:
        theta = np.asarray(theta, dtype=np.float64)
        if theta.ndim not in (1, 2) or theta.shape[-1] != self.n_basis:
            raise ValueError(
                f"theta must have shape (N_b,) or (A, N_b) with N_b={self.n_basis}, got {theta.shape}"
            )
        return theta

    def _check_rows(self, eta, theta_rows) -> tuple[np.ndarray, np.ndarray]:
        eta = _as_eta(eta)
        theta_rows = np.asarray(theta_rows, dtype=np.float64)
        if theta_rows.shape != (eta.shape[0], self.n_basis):
            raise ValueError(
                f"theta_rows must have shape (M, N_b)=({eta.shape[0]}, {self.n_basis}), "
                f"got {theta_rows.shape}"
            )
        return eta, theta_rows

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_basis={self.n_basis}, path_length={self.path_length!r})"

    def __eq__(self, other) -> bool:
        return (
            type(self) is type(other)
            and self.n_basis == other.n_basis
            and self.path_length == other.path_length
        )

    __hash__ = None  # mutable-looking value object


class PiecewiseLinear(_Parametrization):
    """Periodic piece-wise linear regressors on a closed path, (2-10)/(2-11) adapted to a closed path.

    Knots ``tau_i = i * L / N_b`` for ``i = 0..N_b-1`` (``L = path_length``, metres).  On segment
    ``tau_i <= eta < tau_{i+1}`` the only non-zero regressors are, with ``w = (eta - tau_i) N_b / L``,
    ``h_i = 1 - w`` and ``h_{i+1} = w`` (2-10); the last knot interpolates towards knot 0 at
    ``eta = L`` (wrap).  ``eta`` is taken modulo ``L``.  ``theta_i`` is the profile value at knot i.

    Parameters
    ----------
    n_basis : int
        Number of knots ``N_b >= 2``.
    path_length : float
        Closed-path arc length ``L`` in metres, ``> 0``.
    """

    kind = "piecewise_linear"

    def __init__(self, n_basis: int, path_length: float):
        n, length = _check_common(n_basis, path_length)
        if n < 2:
            raise ValueError(f"piecewise_linear needs n_basis >= 2, got {n}")
        self.n_basis = n
        self.path_length = length
        self._scale = n / length

    @property
    def scale(self) -> float:
        """N_b / L, knots per metre."""
        return self._scale

    def compiled_terms(self) -> tuple:
        """(kind 0, scale 1/m, no frequencies): the parametrization as ``profile_mean_and_variance`` takes it."""
        return 0, self._scale, _NO_OMEGA

    def _active(self, eta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Active knot indices ``i0, i1`` (M,) int and weight ``w`` (M,) of knot ``i1`` (2-10)."""
        u = np.mod(eta, self.path_length) * self._scale
        i0 = np.floor(u).astype(np.intp)
        w = u - i0
        i0 %= self.n_basis  # u == N_b from rounding -> knot 0 with w = 0
        i1 = i0 + 1
        i1[i1 == self.n_basis] = 0
        return i0, i1, w

    def regressors(self, eta) -> np.ndarray:
        """Dense regressor matrix (2-9)/(2-10): eta (M,) metres -> H (M, N_b); rows sum to 1."""
        eta = _as_eta(eta)
        i0, i1, w = self._active(eta)
        h = np.zeros((eta.shape[0], self.n_basis))
        rows = np.arange(eta.shape[0])
        h[rows, i0] = 1.0 - w
        h[rows, i1] += w
        return h

    def evaluate(self, eta, theta) -> np.ndarray:
        """Profile ``h(eta)^T theta`` (2-8) without forming H.

        eta (M,) metres; theta (N_b,) -> (M,), or theta (A, N_b) -> (A, M).  Units follow theta.
        """
        eta = _as_eta(eta)
        theta = self._check_theta(theta)
        i0, i1, w = self._active(eta)
        return theta[..., i0] * (1.0 - w) + theta[..., i1] * w

    def evaluate_at(self, eta, theta_rows) -> np.ndarray:
        """Row-wise profile (2-8): eta (M,) metres, theta_rows (M, N_b) -> (M,), row m at eta[m]."""
        eta, theta_rows = self._check_rows(eta, theta_rows)
        i0, i1, w = self._active(eta)
        rows = np.arange(eta.shape[0])
        return theta_rows[rows, i0] * (1.0 - w) + theta_rows[rows, i1] * w


class Fourier(_Parametrization):
    """Truncated Fourier series (2-12)/(2-13), ``N_b = 2C + 1`` odd.

    For ``i = 1..N_b`` (1-based as in the thesis): ``i`` odd -> ``h_i = cos(2 pi floor(i/2) eta / L)``
    (so ``h_1 = 1``), ``i`` even -> ``h_i = sin(2 pi floor(i/2) eta / L)``.  Column ``j = i - 1`` of
    the (M, N_b) arrays holds ``h_i``.  ``L = path_length`` in metres; the series is L-periodic.

    Parameters
    ----------
    n_basis : int
        ``N_b``, odd and ``>= 1`` (``N_b = 1`` is a constant bias).
    path_length : float
        Closed-path arc length ``L`` in metres, ``> 0``.
    """

    kind = "fourier"

    def __init__(self, n_basis: int, path_length: float):
        n, length = _check_common(n_basis, path_length)
        if n < 1 or n % 2 == 0:
            raise ValueError(f"fourier needs an odd n_basis >= 1 (N_b = 2C+1), got {n}")
        self.n_basis = n
        self.path_length = length
        i = np.arange(1, n + 1)
        self._omega = 2.0 * np.pi * (i // 2) / length  # rad / metre, (N_b,)
        self._is_cos = (i % 2) == 1

    @property
    def omega(self) -> np.ndarray:
        """(N_b,) angular frequency of each regressor, rad/m (never written)."""
        return self._omega

    @property
    def is_cos(self) -> np.ndarray:
        """(N_b,) bool: whether each regressor is a cosine (else a sine)."""
        return self._is_cos

    def compiled_terms(self) -> tuple:
        """(kind 1, no scale, omega (N_b,) rad/m): the parametrization as ``profile_mean_and_variance`` takes it."""
        return 1, 0.0, self._omega

    def regressors(self, eta) -> np.ndarray:
        """Regressor matrix (2-13): eta (M,) metres -> H (M, N_b)."""
        phase = _as_eta(eta)[:, None] * self._omega
        return np.where(self._is_cos, np.cos(phase), np.sin(phase))

    def evaluate(self, eta, theta) -> np.ndarray:
        """Profile (2-12): eta (M,) metres; theta (N_b,) -> (M,), or theta (A, N_b) -> (A, M)."""
        theta = self._check_theta(theta)
        return theta @ self.regressors(eta).T

    def evaluate_at(self, eta, theta_rows) -> np.ndarray:
        """Row-wise profile (2-12): eta (M,) metres, theta_rows (M, N_b) -> (M,), row m at eta[m]."""
        eta, theta_rows = self._check_rows(eta, theta_rows)
        return np.einsum("mi,mi->m", self.regressors(eta), theta_rows)


KINDS = {PiecewiseLinear.kind: PiecewiseLinear, Fourier.kind: Fourier}
_NO_OMEGA = np.zeros(0)


@njit(cache=True)
def profile_mean_and_variance(kind, theta_row, eta, path_length, scale, omega, variance_floor, mean, var):
    """(2-7)/(2-8) of one anchor: mean[m] = h(η_m)ᵀ θ_b̄ and var[m] = max(h(η_m)ᵀ θ_σ², floor) at
    eta (M,) m into mean, var (M,). theta_row (2, N_b): the mean and variance parameters.
    kind 0: piece-wise linear (2-10) on N_b knots spaced 1/scale m, wrapping to knot 0; kind 1:
    Fourier (2-12) with angular frequencies omega (N_b,) rad/m, cos for even columns (h_1 = 1),
    sin for odd."""
    n = theta_row.shape[1]
    for m in range(eta.shape[0]):
        if kind == 0:
            u = (eta[m] % path_length) * scale
            i0 = int(math.floor(u))
            w = u - i0
            i0 %= n  # u == N_b from rounding -> knot 0 with w = 0
            i1 = i0 + 1
            if i1 == n:
                i1 = 0
            b = theta_row[0, i0] * (1.0 - w) + theta_row[0, i1] * w
            v = theta_row[1, i0] * (1.0 - w) + theta_row[1, i1] * w
        else:
            b = 0.0
            v = 0.0
            for j in range(n):
                phase = eta[m] * omega[j]
                h = math.cos(phase) if j % 2 == 0 else math.sin(phase)
                b += h * theta_row[0, j]
                v += h * theta_row[1, j]
        mean[m] = b
        var[m] = max(v, variance_floor)


def make_parametrization(kind: str, n_basis: int, path_length: float):
    """Build a parametrization (2-10)/(2-12) by name.

    kind : ``"piecewise_linear"`` or ``"fourier"``; n_basis : N_b; path_length : L in metres.
    Raises ValueError for an unknown kind (naming the allowed kinds) or invalid N_b / L.
    """
    try:
        cls = KINDS[kind]
    except (KeyError, TypeError):
        raise ValueError(f"unknown parametrization kind {kind!r}; allowed: {sorted(KINDS)}") from None
    return cls(n_basis, path_length)


def fit_least_squares(parametrization, eta, values, ridge: float = 1e-9) -> np.ndarray:
    """Ridge least-squares fit of a profile (2-8) to samples.

    Returns theta (N_b,) minimising ``||values - H theta||^2 + lam ||theta||^2`` with
    ``H = parametrization.regressors(eta)`` (M, N_b) and ``lam = ridge * trace(H^T H) / N_b``
    (scale-free).  eta (M,) metres, values (M,) in the profile's units; ``ridge >= 0``.
    Solved as an augmented least-squares problem (no normal equations).
    """
    eta = _as_eta(eta)
    values = np.asarray(values, dtype=np.float64)
    values = values.reshape(1) if values.ndim == 0 else values
    if values.shape != eta.shape:
        raise ValueError(f"values must have shape {eta.shape} like eta, got {values.shape}")
    if not (np.all(np.isfinite(eta)) and np.all(np.isfinite(values))):
        raise ValueError("eta and values must be finite")
    ridge = float(ridge)
    if not np.isfinite(ridge) or ridge < 0.0:
        raise ValueError(f"ridge must be finite and >= 0, got {ridge!r}")
    h = parametrization.regressors(eta)
    n = h.shape[1]
    lam = ridge * np.einsum("mi,mi->", h, h) / n
    if lam > 0.0:
        h = np.vstack([h, np.sqrt(lam) * np.eye(n)])
        values = np.concatenate([values, np.zeros(n)])
    return np.linalg.lstsq(h, values, rcond=None)[0]


class BiasTables(NamedTuple):
    """Bias profiles as the compiled kernels take them (``BiasProfiles.compiled_tables``): kind
    (−1: no profile, 0: piece-wise linear, 1: Fourier, as ``profile_mean_and_variance``), theta
    (A, 2, N_b) the mean [m] and variance [m²] parameters, scale 1/m and omega (N_b,) rad/m of
    the parametrization, the variance floor m²."""

    kind: int
    theta: np.ndarray
    scale: float
    omega: np.ndarray
    floor: float


#: the tables of no profile (an estimator flying without θ)
NO_BIAS_TABLES = BiasTables(-1, np.zeros((0, 2, 0)), 0.0, np.zeros(0), 0.0)


class BiasProfiles:
    """Per-anchor bias mean and variance profiles (2-7) in regressor form (2-8).

    ``mean_a(eta) = h(eta)^T theta_mean[a]`` (metres) and
    ``sigma^2_a(eta) = max(h(eta)^T theta_var[a], variance_floor)`` (metres^2).

    Parameters
    ----------
    parametrization : PiecewiseLinear or Fourier
        Shared regressors h (N_b,).
    theta_mean, theta_var : array_like, (A, N_b)
        Mean [m] and variance [m^2] parameters per anchor; finite.
    variance_floor : float
        Lower bound on the variance profile [m^2], finite and ``>= 0``.

    ``theta_mean`` / ``theta_var`` are views of one (A, 2, N_b) array, so the hot-loop
    :meth:`mean_and_variance` evaluates both in one pass.
    """

    def __init__(self, parametrization, theta_mean, theta_var, variance_floor: float = 0.0):
        if not isinstance(parametrization, _Parametrization):
            raise ValueError(f"parametrization must be PiecewiseLinear or Fourier, got {parametrization!r}")
        n = parametrization.n_basis
        tm = np.array(theta_mean, dtype=np.float64)
        tv = np.array(theta_var, dtype=np.float64)
        for name, t in (("theta_mean", tm), ("theta_var", tv)):
            if t.ndim != 2 or t.shape[1] != n:
                raise ValueError(f"{name} must have shape (A, N_b) with N_b={n}, got {t.shape}")
            if not np.all(np.isfinite(t)):
                raise ValueError(f"{name} must be finite")
        if tm.shape != tv.shape:
            raise ValueError(f"theta_mean {tm.shape} and theta_var {tv.shape} must have the same shape")
        floor = float(variance_floor)
        if not np.isfinite(floor) or floor < 0.0:
            raise ValueError(f"variance_floor must be finite and >= 0 (m^2), got {variance_floor!r}")
        self.parametrization = parametrization
        self.variance_floor = floor
        self._theta = np.stack([tm, tv], axis=1)  # (A, 2, N_b)

    @classmethod
    def zeros(cls, parametrization, n_anchors: int) -> "BiasProfiles":
        """No bias: mean 0, variance 0 for ``n_anchors`` anchors, thetas (A, N_b) of zeros."""
        a = operator.index(n_anchors)
        if a < 0:
            raise ValueError(f"n_anchors must be >= 0, got {a}")
        z = np.zeros((a, parametrization.n_basis))
        return cls(parametrization, z, z)

    @property
    def n_anchors(self) -> int:
        """Number of anchors A."""
        return self._theta.shape[0]

    @property
    def theta_mean(self) -> np.ndarray:
        """Mean parameters (A, N_b), metres (a view)."""
        return self._theta[:, 0]

    @property
    def theta_var(self) -> np.ndarray:
        """Variance parameters (A, N_b), metres^2 (a view)."""
        return self._theta[:, 1]

    def _row(self, anchor: int) -> np.ndarray:
        a = operator.index(anchor)
        if not 0 <= a < self._theta.shape[0]:
            raise IndexError(f"anchor {a} out of range for {self._theta.shape[0]} anchors")
        return self._theta[a]

    def mean(self, anchor: int, eta) -> np.ndarray:
        """Bias mean (2-7) of ``anchor`` at eta (M,) metres -> (M,) metres."""
        return self.parametrization.evaluate(eta, self._row(anchor)[0])

    def variance(self, anchor: int, eta) -> np.ndarray:
        """Bias variance (2-7), floored, of ``anchor`` at eta (M,) metres -> (M,) metres^2."""
        return np.maximum(self.parametrization.evaluate(eta, self._row(anchor)[1]), self.variance_floor)

    def mean_and_variance(self, anchor: int, eta) -> tuple[np.ndarray, np.ndarray]:
        """Mean (M,) [m] and floored variance (M,) [m^2] (2-7) of ``anchor`` at eta (M,), one pass
        (compiled: ``profile_mean_and_variance``; the vehicle asks for 7 path variables at every
        range)."""
        eta = _as_eta(eta)
        row = self._row(anchor)
        p = self.parametrization
        mean, var = np.empty(eta.shape[0]), np.empty(eta.shape[0])
        kind, scale, omega = p.compiled_terms()
        profile_mean_and_variance(kind, row, eta, p.path_length, scale, omega, self.variance_floor, mean, var)
        return mean, var

    def compiled_tables(self) -> BiasTables:
        """The profiles as the compiled kernels take them (``BiasTables``; theta is this object's
        own (A, 2, N_b) array, never written)."""
        kind, scale, omega = self.parametrization.compiled_terms()
        return BiasTables(kind, self._theta, float(scale), np.ascontiguousarray(omega, dtype=np.float64),
                          float(self.variance_floor))

    def to_dict(self) -> dict:
        """Plain-type snapshot: ``{"kind", "n_basis", "path_length", "theta_mean", "theta_var",
        "variance_floor"}``; thetas are (A, N_b) float64 copies."""
        p = self.parametrization
        return {
            "kind": p.kind,
            "n_basis": int(p.n_basis),
            "path_length": float(p.path_length),
            "theta_mean": self.theta_mean.copy(),
            "theta_var": self.theta_var.copy(),
            "variance_floor": float(self.variance_floor),
        }

    @classmethod
    def from_dict(cls, d) -> "BiasProfiles":
        """Inverse of :meth:`to_dict`; validates keys, shapes (A, N_b) and finiteness (ValueError)."""
        keys = ("kind", "n_basis", "path_length", "theta_mean", "theta_var")
        missing = [k for k in keys if k not in d]
        if missing:
            raise ValueError(f"bias profiles dict is missing keys {missing}")
        p = make_parametrization(d["kind"], d["n_basis"], d["path_length"])
        return cls(p, d["theta_mean"], d["theta_var"], d.get("variance_floor", 0.0))

    def __repr__(self) -> str:
        return (
            f"BiasProfiles({self.parametrization!r}, n_anchors={self.n_anchors}, "
            f"variance_floor={self.variance_floor!r})"
        )
