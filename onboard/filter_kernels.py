"""The compiled arithmetic of one step of the online estimator (section 3-1), on plain arrays.

The state is p (3,) m, v (3,) m/s (world frame, z up), R (3, 3) body → world, and the error-state
covariance P (n, n) over (δp, δv, δ[, δb_g, …]) with position first (n = 9, 12 with a gyro-bias
state; the SBE appends θ). Every kernel writes its outputs into arrays the caller gives:

* ``predict_state``: the prediction (3-2) over dt s with the step's mean specific force and
  body rate, its Jacobian F and P_out = F P Fᵀ + Q;
* ``linear_height_update``: the Kalman update (3-3) with a direct measurement of p_z;
* ``sigma_positions``, ``unscented_update_from`` (and ``unscented_update_no_bias``, both in one
  call): the unscented range update (3-5)–(3-9), exact with 7 distinct sigma positions, and
  ``unscented_difference_update_from``, the same update of a TDOA range difference;
* ``apply_correction``: the error-state correction x ⊕ dx, R ← R exp([[δ]]×).

``uwb_ibe.onboard.estimator`` builds the filter around them (``OnlineEstimator`` and its in-place
periods on ``FilterArrays``), ``uwb_ibe.onboard.sbe`` and ``uwb_ibe.onboard.sbe_kernels`` its augmented steps.
Each kernel's ``.py_func`` is the same code uncompiled.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from uwb_ibe.protocol.rotation import GRAVITY as _G, so3_exp_into

__all__ = ["linear_height_update", "sigma_positions", "unscented_update_no_bias", "unscented_update_from",
           "unscented_difference_update_from", "apply_correction", "predict_state"]

GRAVITY = np.array(_G)  # m/s², world frame (z up)
GRAVITY_Z = float(_G[2])

_NO_BIAS = np.zeros(7)


@njit(cache=True)
def linear_height_update(P, innovation, noise_var, dx, P_post):
    """Kalman update (3-3) with a direct measurement of the height p_z (state index 2):
    K = P[:, 2] / (P₂₂ + noise_var), dx = K · innovation (n,), P_post = P − K P[2, :] (n, n)."""
    n = P.shape[0]
    s = P[2, 2] + noise_var
    K = np.empty(n)
    for i in range(n):
        K[i] = P[i, 2] / s
        dx[i] = K[i] * innovation
    for i in range(n):
        for j in range(n):
            P_post[i, j] = P[i, j] - K[i] * P[2, j]


@njit(cache=True)
def sigma_positions(x_p, P, pts, chol):
    """The 7 distinct sigma-point positions of ``unscented_range_update`` into pts (7, 3) m:
    x⁻, x⁻ + L₁₁[:, j], x⁻ − L₁₁[:, j] (j = 0..2), L₁₁ = chol(n P₁₁) (n = P's size); its
    entries (l00, l10, l20, l11, l21, l22) into chol (6,). False if n P₁₁ is not positive
    definite (also NaN)."""
    n = P.shape[0]
    a00, a01, a02 = n * P[0, 0], n * P[0, 1], n * P[0, 2]
    a11, a12, a22 = n * P[1, 1], n * P[1, 2], n * P[2, 2]
    d0 = a00
    if not d0 > 0.0:  # also NaN; a negative pivot would make the root NaN
        return False
    l00 = math.sqrt(d0)
    l10, l20 = a01 / l00, a02 / l00
    d1 = a11 - l10 * l10
    if not d1 > 0.0:
        return False
    l11 = math.sqrt(d1)
    l21 = (a12 - l20 * l10) / l11
    d2 = a22 - l20 * l20 - l21 * l21
    if not d2 > 0.0:
        return False
    l22 = math.sqrt(d2)
    chol[0], chol[1], chol[2], chol[3], chol[4], chol[5] = l00, l10, l20, l11, l21, l22
    # row j of the ± offsets: column j of L₁₁
    for k in range(3):
        pts[0, k] = x_p[k]
    off = ((l00, l10, l20), (0.0, l11, l21), (0.0, 0.0, l22))
    for j in range(3):
        for k in range(3):
            pts[1 + j, k] = x_p[k] + off[j][k]
            pts[4 + j, k] = x_p[k] - off[j][k]
    return True


@njit(cache=True)
def unscented_update_no_bias(x_p, P, anchor, z, noise_var, dx, P_post):
    """``sigma_positions`` then ``unscented_update_from`` without a bias profile, in one call.
    Returns (ok, z − ȳ, P_y); ok False: n P₁₁ is not positive definite (nothing written)."""
    pts = np.empty((7, 3))
    chol = np.empty(6)
    if not sigma_positions(x_p, P, pts, chol):
        return False, 0.0, 0.0
    innovation, P_y = unscented_update_from(P, pts, chol, anchor, z, noise_var, _NO_BIAS, _NO_BIAS, False, dx, P_post)
    return True, innovation, P_y


@njit(cache=True)
def unscented_update_from(P, pts, chol, anchor, z, noise_var, b_mean, b_var, with_bias, dx, P_post):
    """(3-6)–(3-9) from the sigma positions and factor of ``sigma_positions``: the predicted
    ranges ‖p_a − x⁽ⁱ⁾‖ (+ b̄ at each, with_bias), their mean ȳ and variance P_y (+ the mean σ²
    and Σuwb = noise_var), P_xy and the gain K; writes dx = K (z − ȳ) (n,) and
    P_post = P − K Kᵀ P_y (n, n). Returns (z − ȳ, P_y)."""
    y = np.empty(7)
    for i in range(7):
        d0 = anchor[0] - pts[i, 0]
        d1 = anchor[1] - pts[i, 1]
        d2 = anchor[2] - pts[i, 2]
        y[i] = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    return _update_from_predicted(P, chol, y, z, noise_var, b_mean, b_var, with_bias, dx, P_post)


@njit(cache=True)
def unscented_difference_update_from(P, pts, chol, anchor, reference, z, noise_var, b_mean, b_var, with_bias, dx,
                                     P_post):
    """``unscented_update_from`` for a TDOA range difference (``uwb_ibe.protocol.ranging``): the
    predicted measurement at each sigma position is ‖p_B − x⁽ⁱ⁾‖ − ‖p_A − x⁽ⁱ⁾‖ (anchor p_B,
    reference p_A, (3,) m each), + b̄ at each (with_bias): here the difference's mean
    b̄_B − b̄_A (7,) m, and b_var its variance σ²_B + σ²_A (7,) m² (the anchors' profiles
    independent). Writes dx (n,) and P_post (n, n); returns (z − ȳ, P_y)."""
    y = np.empty(7)
    for i in range(7):
        d0 = anchor[0] - pts[i, 0]
        d1 = anchor[1] - pts[i, 1]
        d2 = anchor[2] - pts[i, 2]
        r0 = reference[0] - pts[i, 0]
        r1 = reference[1] - pts[i, 1]
        r2 = reference[2] - pts[i, 2]
        y[i] = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) - math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    return _update_from_predicted(P, chol, y, z, noise_var, b_mean, b_var, with_bias, dx, P_post)


@njit(cache=True, inline="always")
def _update_from_predicted(P, chol, y, z, noise_var, b_mean, b_var, with_bias, dx, P_post):
    """(3-6)–(3-9) from the bias-free predicted measurements y (7,) m at the 7 sigma positions
    of ``sigma_positions`` (y is written: + b̄ where with_bias) and its factor chol (6,)."""
    n = P.shape[0]
    l00, l10, l20, l11, l21, l22 = chol[0], chol[1], chol[2], chol[3], chol[4], chol[5]
    var_mean = 0.0
    if with_bias:
        for i in range(7):
            y[i] = y[i] + b_mean[i]
        var_mean = (2 * (n - 3) * b_var[0] + (b_var[1] + b_var[2] + b_var[3] + b_var[4] + b_var[5]
                                              + b_var[6])) / (2 * n)
    # pts[0] stands for 2(n − 3) sigma points, pts[1:7] for one each
    m0 = 2 * (n - 3)
    y_bar = (m0 * y[0] + (y[1] + y[2] + y[3] + y[4] + y[5] + y[6])) / (2 * n)
    s = 0.0
    for i in range(1, 7):
        s += (y[i] - y_bar) * (y[i] - y_bar)
    dy0 = y[0] - y_bar
    P_y = (m0 * dy0 * dy0 + s) / (2 * n) + var_mean + noise_var  # (3-7)
    w0 = ((y[1] - y_bar) - (y[4] - y_bar)) / (2 * n)
    w1 = ((y[2] - y_bar) - (y[5] - y_bar)) / (2 * n)
    w2 = ((y[3] - y_bar) - (y[6] - y_bar)) / (2 * n)
    # u = L₁₁⁻ᵀ w (back substitution with the upper-triangular L₁₁ᵀ)
    u2 = w2 / l22
    u1 = (w1 - l21 * u2) / l11
    u0 = (w0 - l10 * u1 - l20 * u2) / l00
    c0, c1, c2 = n * u0, n * u1, n * u2
    innovation = z - y_bar
    K = np.empty(n)
    for i in range(n):
        K[i] = (P[i, 0] * c0 + P[i, 1] * c1 + P[i, 2] * c2) / P_y  # (3-8), (3-9)
        dx[i] = K[i] * innovation
    for i in range(n):
        for j in range(n):
            P_post[i, j] = P[i, j] - K[i] * K[j] * P_y
    return innovation, P_y


@njit(cache=True)
def _rotate(R, dR, out):
    """out = R dR, (3, 3) each."""
    for i in range(3):
        for j in range(3):
            out[i, j] = R[i, 0] * dR[0, j] + R[i, 1] * dR[1, j] + R[i, 2] * dR[2, j]


@njit(cache=True)
def apply_correction(p, v, R, dx, p_out, v_out, R_out):
    """The error-state correction x ⊕ dx: p_out = p + dx[0:3] (3,) m, v_out = v + dx[3:6] (3,)
    m/s, R_out = R exp([[dx[6:9]]]×) (3, 3) (dx[9:], if any, is the caller's)."""
    for k in range(3):
        p_out[k] = p[k] + dx[k]
        v_out[k] = v[k] + dx[3 + k]
    dR = np.empty((3, 3))
    so3_exp_into(dx[6], dx[7], dx[8], dR)
    _rotate(R, dR, R_out)


@njit(cache=True)
def predict_state(p, v, R, P, acc, gyro, dt, Q, F, p_out, v_out, R_out, P_out):
    """(3-2) over dt (s): p (3,) m, v (3,) m/s, R (3, 3) with the mean specific force acc (3,)
    m/s² (body) and rate gyro (3,) rad/s → p_out, v_out, R_out; the Jacobian F (n, n) of
    (δp, δv, δ) written into F (callers such as the SBE use it), and P_out = F P Fᵀ + Q (n, n).
    n = P's size: 9, or 12 with a gyro-bias error δb_g (indices 9:12; gyro is then the corrected
    rate, and δ̇ = −[[ω]]× δ − δb_g gives F[6:9, 9:12] = −dt I to first order)."""
    n = P.shape[0]
    G = GRAVITY_Z
    aw = np.empty(3)
    for i in range(3):
        aw[i] = R[i, 0] * acc[0] + R[i, 1] * acc[1] + R[i, 2] * acc[2]
    aw[2] += G
    for i in range(3):
        p_out[i] = p[i] + dt * v[i] + (0.5 * dt * dt) * aw[i]
        v_out[i] = v[i] + dt * aw[i]
    dR = np.empty((3, 3))
    so3_exp_into(gyro[0] * dt, gyro[1] * dt, gyro[2] * dt, dR)
    # Ra = R [[acc]]× with the rotation before this step
    ax, ay, az = acc[0], acc[1], acc[2]
    Ra = np.empty((3, 3))
    for i in range(3):
        r0, r1, r2 = R[i, 0], R[i, 1], R[i, 2]
        Ra[i, 0] = r1 * az - r2 * ay
        Ra[i, 1] = -r0 * az + r2 * ax
        Ra[i, 2] = r0 * ay - r1 * ax
    _rotate(R, dR, R_out)
    for i in range(n):
        for j in range(n):
            F[i, j] = 1.0 if i == j else 0.0
    for i in range(3):
        F[i, 3 + i] = dt
        for j in range(3):
            F[i, 6 + j] = (-0.5 * dt * dt) * Ra[i, j]
            F[3 + i, 6 + j] = -dt * Ra[i, j]
            F[6 + i, 6 + j] = dR[j, i]  # exp(−[[ω dt]]×)
        if n > 9:
            F[6 + i, 9 + i] = -dt
    FP = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            acc_ = 0.0
            for k in range(n):
                acc_ += F[i, k] * P[k, j]
            FP[i, j] = acc_
    for i in range(n):
        for j in range(n):
            acc_ = 0.0
            for k in range(n):
                acc_ += FP[i, k] * F[j, k]
            P_out[i, j] = acc_ + Q[i, j]
