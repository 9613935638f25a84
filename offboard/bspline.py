"""Uniform cubic B-splines in time: the basis of the lap MAP's trajectory and bias trajectories.

A spline on [t0, t1] with ``n_segments`` uniform segments of length dt s has
``n_control = n_segments + 3`` control points c (n_control, D); at time t in segment i, with
u = (t − t0)/dt − i ∈ [0, 1), its value is Σ_j W_j c[i + j] over 4 consecutive control points,
W = (1, u, u², u³) M with the cubic B-spline basis matrix M (thesis 5-1-1, the position and
quaternion splines of (6-7) and the bias trajectories b_a(t) of (5-5)). First and second time
derivatives (1/s, 1/s²) use the derivative of that row. The basis rows, the banded normal
equations of a least-squares fit and the evaluation are compiled (numba).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["UniformCubicBSpline", "bias_trajectory_spline"]

_M = np.array([[1.0, 4.0, 1.0, 0.0], [-3.0, 0.0, 3.0, 0.0], [3.0, -6.0, 3.0, 0.0], [-1.0, 3.0, -3.0, 1.0]]) / 6.0


@njit(cache=True)
def _basis(t, t0, dt, n_segments, order):
    """(first control index (M,), weights (M, 4)) of the uniform cubic B-spline at t (M,): the
    row (1, u, u², u³) — or its first or second derivative in t — times the basis matrix M."""
    n = t.shape[0]
    first = np.empty(n, np.int64)
    W = np.empty((n, 4))
    for m in range(n):
        x = (t[m] - t0) / dt
        i = min(max(int(math.floor(x)), 0), n_segments - 1)
        u = x - i
        if order == 0:
            U = (1.0, u, u * u, u * u * u)
        elif order == 1:
            U = (0.0, 1.0 / dt, 2.0 * u / dt, 3.0 * u * u / dt)
        else:
            U = (0.0, 0.0, 2.0 / (dt * dt), 6.0 * u / (dt * dt))
        first[m] = i
        for j in range(4):
            W[m, j] = U[0] * _M[0, j] + U[1] * _M[1, j] + U[2] * _M[2, j] + U[3] * _M[3, j]
    return first, W


@njit(cache=True)
def _banded_normal_equations(first, W, values, n):
    """BᵀB in upper banded form (4, n) (band[3 − d, j] = (BᵀB)[j − d, j]) and Bᵀ values (n, D)
    for basis rows with first control index first (M,) and weights W (M, 4)."""
    band = np.zeros((4, n))
    rhs = np.zeros((n, values.shape[1]))
    for m in range(first.shape[0]):
        i = first[m]
        for a in range(4):
            for d in range(4 - a):
                band[3 - d, i + a + d] += W[m, a] * W[m, a + d]
            for k in range(values.shape[1]):
                rhs[i + a, k] += W[m, a] * values[m, k]
    return band, rhs


@njit(cache=True)
def _combine(first, W, control, out):
    """out[m] = Σ_j W[m, j] control[first[m] + j] (M, D): the spline's values from its basis
    rows, summed over j in order (for D ≥ 2 the arithmetic of ``einsum("mj,mjd->md")`` over
    the gathered points, bit for bit, without the (M, 4, D) gather)."""
    for m in range(first.shape[0]):
        i = first[m]
        for d in range(control.shape[1]):
            s = 0.0
            for j in range(4):
                s += W[m, j] * control[i + j, d]
            out[m, d] = s


class UniformCubicBSpline:
    """Uniform cubic B-spline basis on [t0, t1] with ``n_segments`` segments.

    ``basis(t, order)`` → (first control index i (M,), weights W (M, 4)): value (order 0), first
    (1, 1/s) or second (2, 1/s²) time derivative of Σ_j W[:, j] c[i + j]. Control points:
    ``n_control = n_segments + 3``.
    """

    def __init__(self, t0: float, t1: float, knot_spacing: float = 0.5):
        if not t1 > t0:
            raise ValueError(f"spline interval must have t1 > t0, got [{t0}, {t1}]")
        self.t0 = float(t0)
        self.n_segments = max(1, int(round((t1 - t0) / knot_spacing)))
        self.dt = (float(t1) - self.t0) / self.n_segments
        self.n_control = self.n_segments + 3

    def basis(self, t, order: int = 0):
        if order not in (0, 1, 2):
            raise ValueError("order must be 0, 1 or 2")
        return _basis(np.ascontiguousarray(np.asarray(t, dtype=np.float64).reshape(-1)), self.t0, self.dt,
                      self.n_segments, order)

    def fit(self, t, values, ridge: float = 1e-6) -> np.ndarray:
        """Least-squares control points (n_control, D) of samples values (M, D) at times t (M,):
        (BᵀB + ridge I) c = Bᵀ values, B (M, n_control) the basis matrix. BᵀB is banded (a
        sample touches 4 consecutive points), so it is built as its 4 diagonals and solved by a
        banded Cholesky (``scipy.linalg.solveh_banded``)."""
        from scipy.linalg import solveh_banded

        i, W = self.basis(t)
        values = np.asarray(values, dtype=np.float64)
        band, rhs = _banded_normal_equations(i, W, values, self.n_control)
        band[3] += ridge
        return solveh_banded(band, rhs, check_finite=False)

    def evaluate(self, control, t, order: int = 0) -> np.ndarray:
        """Σ_j W[:, j] c[i + j] at t (M,): control (n_control, D) → (M, D), the value (order 0)
        or its first or second time derivative."""
        i, W = self.basis(t, order)
        control = np.ascontiguousarray(control, dtype=np.float64)
        if control.ndim != 2 or control.shape[0] != self.n_control:
            raise ValueError(f"control must have shape ({self.n_control}, D), got {control.shape}")
        out = np.empty((i.shape[0], control.shape[1]))
        _combine(i, W, control, out)
        return out


def bias_trajectory_spline(spline: UniformCubicBSpline, bias_control_points: int) -> UniformCubicBSpline:
    """IBE's bias-trajectory spline b_a(t) (5-5): ``bias_control_points`` N_c control points
    uniformly over the interval of the trajectory's ``spline`` (N_c − 3 segments)."""
    span = spline.n_segments * spline.dt
    return UniformCubicBSpline(spline.t0, spline.t0 + span, span / (bias_control_points - 3))
