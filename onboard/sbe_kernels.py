"""The compiled steps of the Sequential Bias Estimator (chapter 4), on plain arrays.

The augmented state is x̃ = (p, v, R(δ), θ_b̄), θ_b̄ (A·N_b,) m the truncated-Fourier coefficients
(2-12)/(2-13) of every anchor's mean bias, with the covariance P̃ (n, n), n = 9 + A·N_b, over
(δp, δv, δ, θ_1, …, θ_A). Every kernel works in place on the arrays the caller gives:

* ``augmented_predict``: the augmented part of (4-1) — P̃_xx the parent's F P Fᵀ + Q (9, 9),
  P̃_xθ ← F P̃_xθ, P̃_θθ += Σbias (m² per prediction step);
* ``augmented_range_update``: the simplex-UKF range update (4-2)–(4-5) and its gain (3-9) by the
  fast exact form of ``uwb_ibe.onboard.sbe``'s module doc — the distinct sigma points of s = (p, θ_a)
  only, through a k × k Cholesky factor of the reversed P̃_ss (``_reversed_cholesky``),
  k = 3 + N_b;
* ``sbe_predict``, ``sbe_range_update``: ``SequentialBiasEstimator.predict`` and
  ``update_range`` as the compiled filter periods run them, on ``FilterArrays``.

``uwb_ibe.onboard.sbe`` builds the estimator around them (``SequentialBiasEstimator``, whose numpy steps
stay as their reference), ``uwb_ibe.onboard.runner_kernels`` chains ``sbe_predict`` and
``sbe_range_update`` in the runner's period. Each kernel's ``.py_func`` is the same code
uncompiled.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from uwb_ibe.onboard.estimator import correct_leaves
from uwb_ibe.onboard.filter_kernels import predict_state
from uwb_ibe.protocol.path import local_path_variable

__all__ = ["augmented_predict", "augmented_range_update", "sbe_predict", "sbe_range_update"]

@njit(cache=True)
def augmented_predict(P, Pxx, F, bias_var):
    """The augmented part of (4-1), in place on P̃ (n, n): P̃_xx ← Pxx (9, 9, the parent's
    F P_xx Fᵀ + Q), P̃_xθ ← F P̃_xθ with F (9, 9) this step's Jacobian, P̃_θx ← its transpose,
    and P̃_θθ += bias_var (Σbias, m² per step) on the diagonal."""
    n = P.shape[0]
    col = np.empty(9)
    for i in range(9):
        for j in range(9):
            P[i, j] = Pxx[i, j]
    for j in range(9, n):
        for i in range(9):
            acc = 0.0
            for k in range(9):
                acc += F[i, k] * P[k, j]
            col[i] = acc
        for i in range(9):
            P[i, j] = col[i]
            P[j, i] = col[i]
        P[j, j] += bias_var


@njit(cache=True)
def _reversed_cholesky(P, idx, jitter, L):
    """L (k, k) ← chol(J (P̃_ss + jitter I) J), lower, P̃_ss = P[idx][:, idx] (k = idx.size),
    J the reversal: M[i, j] = P̃_ss[k−1−i, k−1−j]. False if a pivot is not positive."""
    k = idx.shape[0]
    for j in range(k):
        s = P[idx[k - 1 - j], idx[k - 1 - j]] + jitter
        for m in range(j):
            s -= L[j, m] * L[j, m]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, k):
            s = P[idx[k - 1 - i], idx[k - 1 - j]]
            for m in range(j):
                s -= L[i, m] * L[j, m]
            L[i, j] = s / d
    return True


@njit(cache=True)
def augmented_range_update(P, p, theta, a, sigma_set, anchor, z, noise, path, half, eta, dx):
    """(4-2)–(4-5), (3-9) of ``SequentialBiasEstimator.update_range`` by the fast exact form of the
    module doc, on scalars: the distinct sigma points s̄ + U z_j of s = (p, θ_a) (U upper
    triangular, U Uᵀ = P̃_ss, by the Cholesky factor of the reversed P̃_ss), their η within the
    window (``local_path_variable``), h = ‖p_a − p‖ + h(η)ᵀθ_a, the moments and the gain.

    P (n, n) P̃, updated in place (P̃ − K P̃_y Kᵀ); p (3,) m; theta (A·N_b,) m; a the anchor;
    sigma_set (N_b, Zt (k + 1, k), w (k + 1,), omega (N_b,) rad/m, is_cos (N_b,)): the unit sigma
    set and the Fourier regressors (2-13); anchor (3,) m; z m; noise (Σuwb m², gate g or 0: off);
    path: ``PathTables``, half: the samples of the η window (``local_path_variable``), eta m the
    guess. dx (n,) ← K (z − ȳ).
    Returns (status, z − ȳ, P̃_y): status 0 updated, 1 rejected by the gate (nothing changed
    but P̃'s symmetry), 2 P̃_ss not positive definite even after the retry."""
    nb, Zt, w, omega, is_cos = sigma_set
    uwb_var, gate = noise
    n = P.shape[0]
    k = 3 + nb
    lo = 9 + a * nb
    idx = np.empty(k, dtype=np.int64)
    for i in range(3):
        idx[i] = i
    for i in range(nb):
        idx[3 + i] = lo + i
    # L = chol(J P̃_ss J) (lower), U = J L J; not positive definite (round-off): P̃ symmetrised and
    # the factor retried with a tiny jitter, as the reference does
    L = np.zeros((k, k))
    if not _reversed_cholesky(P, idx, 0.0, L):
        for i in range(n):
            for j in range(i + 1, n):
                sym = (P[i, j] + P[j, i]) * 0.5
                P[i, j] = sym
                P[j, i] = sym
        trace = 0.0
        for i in range(k):
            trace += P[idx[i], idx[i]]
        if not _reversed_cholesky(P, idx, 1e-12 * max(trace, 1e-300), L):
            return 2, 0.0, 0.0
    # sigma points s̄ + Zt U ᵀ, U[r, c] = L[k−1−r, k−1−c]
    npts = Zt.shape[0]
    sbar = np.empty(k)
    for i in range(3):
        sbar[i] = p[i]
    for i in range(nb):
        sbar[3 + i] = theta[a * nb + i]
    pts = np.empty((npts, k))
    for i in range(npts):
        for r in range(k):
            acc = 0.0
            for c in range(r, k):  # U is upper triangular
                acc += Zt[i, c] * L[k - 1 - r, k - 1 - c]
            pts[i, r] = sbar[r] + acc
    pos = np.ascontiguousarray(pts[:, :3])
    y = np.empty(npts)
    if nb == 1:
        for i in range(npts):
            d0, d1, d2 = anchor[0] - pos[i, 0], anchor[1] - pos[i, 1], anchor[2] - pos[i, 2]
            y[i] = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) + pts[i, 3]
    else:
        etas = np.empty(npts)
        local_path_variable(path.padded_points, path.padded_sq, path.table, path.pad, half, path.step, path.length,
                            pos, eta, etas)
        for i in range(npts):
            b = 0.0
            for j in range(nb):
                phase = etas[i] * omega[j]
                b += (math.cos(phase) if is_cos[j] else math.sin(phase)) * pts[i, 3 + j]
            d0, d1, d2 = anchor[0] - pos[i, 0], anchor[1] - pos[i, 1], anchor[2] - pos[i, 2]
            y[i] = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) + b
    y_bar = 0.0
    for i in range(npts):
        y_bar += w[i] * y[i]
    P_y = 0.0
    wdy = np.empty(npts)
    for i in range(npts):
        wdy[i] = w[i] * (y[i] - y_bar)
        P_y += wdy[i] * (y[i] - y_bar)
    P_y += uwb_var
    innovation = z - y_bar
    if gate > 0.0 and innovation * innovation > gate * gate * P_y:
        return 1, innovation, P_y
    # a = Z wdy; Lᵀ (J v) = J a (back substitution); P̃_xy = P̃[:, s] v
    av = np.empty(k)
    for r in range(k):
        acc = 0.0
        for i in range(npts):
            acc += Zt[i, r] * wdy[i]
        av[r] = acc
    u = np.empty(k)  # u = J v
    for r in range(k - 1, -1, -1):
        s = av[k - 1 - r]
        for m in range(r + 1, k):
            s -= L[m, r] * u[m]
        u[r] = s / L[r, r]
    K = np.empty(n)
    for i in range(n):
        acc = 0.0
        for c in range(k):
            acc += P[i, idx[c]] * u[k - 1 - c]
        K[i] = acc / P_y
        dx[i] = K[i] * innovation
    for i in range(n):
        ki = P_y * K[i]
        for j in range(n):
            P[i, j] -= ki * K[j]
    return 0, innovation, P_y


@njit(cache=True, inline="always")
def sbe_predict(est, acc, gyr, dt):
    """``SequentialBiasEstimator.predict`` in place on ``FilterArrays``: (3-2) on the 9 × 9 block,
    then (4-1)'s augmented part with Σbias."""
    # the fields taken out first and the tuples not read again (see uwb_ibe.sim.world.world_period)
    p, v, R, P, Q, F, c = est.p, est.v, est.R, est.P, est.Q, est.F, est.c
    wp, wv, wR, P9, P9_new = est.work.p, est.work.v, est.work.R, est.work.P9, est.work.P9_new
    for i in range(9):
        for j in range(9):
            P9[i, j] = P[i, j]
    predict_state(p, v, R, P9, acc, gyr, dt, Q, F, wp, wv, wR, P9_new)
    augmented_predict(P, P9_new, F, c[3])
    for k in range(3):
        p[k] = wp[k]
        v[k] = wv[k]
        for j in range(3):
            R[k, j] = wR[k, j]


@njit(cache=True, inline="always")
def sbe_range_update(est, anchor, z):
    """``SequentialBiasEstimator.update_range`` in place on ``FilterArrays``. Returns (status,
    z − ȳ): status 0 updated, 1 rejected by the gate, 2 P̃_ss not positive definite."""
    p, v, R, P, extra, f, i, c, augmented = est.p, est.v, est.R, est.P, est.extra, est.f, est.i, est.c, est.augmented
    sigma_set = (est.nb, est.Zt, est.w, est.omega, est.is_cos)
    anchor_p, path, half = est.anchors[anchor], est.path, est.half
    dx, wp, wv, wR = est.work.dx, est.work.p, est.work.v, est.work.R
    status, innovation, P_y = augmented_range_update(P, p, extra, anchor, sigma_set, anchor_p, z, (c[0], c[2]), path,
                                                     half, f[0], dx)
    if status == 2:
        return status, innovation
    f[2] = innovation
    f[3] = P_y
    if status == 1:
        i[2] = 1
        i[1] += 1
    else:
        i[2] = 0
        i[0] += 1
        correct_leaves(p, v, R, extra, augmented, dx, wp, wv, wR)
    return status, innovation
