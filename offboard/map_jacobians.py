"""Analytic residuals and Jacobians of the spline MAP (6-7)–(6-9), compiled (numba).

The same measurement models as the PyTorch functions of ``uwb_ibe.offboard.map_problem`` (their autodiff
Jacobians are the check these are tested against), written out by hand so that one
Levenberg–Marquardt iteration of a 15 s lap costs milliseconds instead of the ~0.1 s of
``torch.func``'s vectorised forward mode:

* accelerometer (5-7): f = R(q̂)ᵀ (p̈ − g) with R(q̂) = H(q)/‖q‖², H(q) the homogeneous quadratic
  form of the rotation matrix (equal to R for a unit q), so ∂f/∂q is ∂(Hᵀa)/∂q /‖q‖² − f 2qᵀ/‖q‖²;
* gyro (5-8): ω = 2 N/‖q‖², N = q_w q̇_v − q̇_w q_v − q_v × q̇_v;
* range (6-8)/(5-5): z − ‖p_a − p‖ − w_bᵀ b, ∂/∂p = (p_a − p)ᵀ/‖p_a − p‖;
* barometer (5-6): z − p_z − o_bar;
* quaternion norm ‖c‖² − 1 and the attitude prior c − c₀ per control point.

Residuals are whitened (divided by their noise std) as in ``uwb_ibe.offboard.map_problem``. Instead of the
dense Jacobian J (residuals × parameters), ``normal_equations`` accumulates JᵀJ and Jᵀr straight
from the local blocks: each IMU sample touches the 4 position and 4 quaternion control points of
its segment (28 columns), each range its 4 position control points and its anchor's bias
parameters (13 or 16 columns), each barometer sample 4 z control points and o_bar (5 columns).
The Huber loss enters as IRLS weights on the range rows (``uwb_ibe.offboard.map_problem.huber_weight``).

Parameter vector x (n,): [c_p (K·3), c_q (K·4), range bias (A·L), o_bar (1)] (``_Assembler``).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from uwb_ibe.protocol.rotation import GRAVITY

__all__ = ["imu_rows", "range_rows", "baro_rows", "CompiledProblem", "solver_order", "solve_arrow"]

_GZ = float(GRAVITY[2])


@njit(cache=True)
def imu_rows(x, K, seg, w0, w1, w2, acc, gyr, scale, r, J, with_jacobian):
    """(5-7), (5-8) of every averaged IMU sample. x (n,); seg (Ni,) first control point of each
    sample's segment; w0/w1/w2 (Ni, 4) basis weights of value, first and second derivative;
    acc, gyr (Ni, 3) measurements; scale (Ni, 6) 1/σ of each row. Out: r (Ni, 6) whitened
    residuals, J (Ni, 6, 28) ∂r/∂(c_p of the 4 points (12), c_q of the 4 points (16)) if
    ``with_jacobian``."""
    n_imu = seg.shape[0]
    oq = 3 * K
    du = np.empty((3, 4))       # ∂u/∂q
    dq = np.empty((6, 4))       # ∂(f, ω)/∂q
    dqd = np.zeros((6, 4))      # ∂(f, ω)/∂q̇ (f does not depend on q̇)
    dN = np.empty((3, 4))
    dNd = np.empty((3, 4))
    hm = np.empty((3, 3))
    for k in range(n_imu):
        s = seg[k]
        ax = 0.0
        ay = 0.0
        az = 0.0
        qw = qx = qy = qz = 0.0
        dw = dx = dy = dz = 0.0
        for j in range(4):
            b = 3 * (s + j)
            ax += w2[k, j] * x[b]
            ay += w2[k, j] * x[b + 1]
            az += w2[k, j] * x[b + 2]
            c = oq + 4 * (s + j)
            qw += w0[k, j] * x[c]
            qx += w0[k, j] * x[c + 1]
            qy += w0[k, j] * x[c + 2]
            qz += w0[k, j] * x[c + 3]
            dw += w1[k, j] * x[c]
            dx += w1[k, j] * x[c + 1]
            dy += w1[k, j] * x[c + 2]
            dz += w1[k, j] * x[c + 3]
        az -= _GZ  # a = p̈ − g
        n2 = qw * qw + qx * qx + qy * qy + qz * qz
        inv_n2 = 1.0 / n2
        # H(q) (homogeneous rotation matrix, body → world); u = Hᵀ a, f = u / ‖q‖²
        h00 = qw * qw + qx * qx - qy * qy - qz * qz
        h11 = qw * qw - qx * qx + qy * qy - qz * qz
        h22 = qw * qw - qx * qx - qy * qy + qz * qz
        h01 = 2.0 * (qx * qy - qw * qz)
        h02 = 2.0 * (qx * qz + qw * qy)
        h10 = 2.0 * (qx * qy + qw * qz)
        h12 = 2.0 * (qy * qz - qw * qx)
        h20 = 2.0 * (qx * qz - qw * qy)
        h21 = 2.0 * (qy * qz + qw * qx)
        f0 = (h00 * ax + h10 * ay + h20 * az) * inv_n2
        f1 = (h01 * ax + h11 * ay + h21 * az) * inv_n2
        f2 = (h02 * ax + h12 * ay + h22 * az) * inv_n2
        # N = q_w q̇_v − q̇_w q_v − q_v × q̇_v, ω = 2 N / ‖q‖²
        n0 = qw * dx - dw * qx - (qy * dz - qz * dy)
        n1 = qw * dy - dw * qy - (qz * dx - qx * dz)
        n3 = qw * dz - dw * qz - (qx * dy - qy * dx)
        o0 = 2.0 * n0 * inv_n2
        o1 = 2.0 * n1 * inv_n2
        o2 = 2.0 * n3 * inv_n2
        r[k, 0] = (acc[k, 0] - f0) * scale[k, 0]
        r[k, 1] = (acc[k, 1] - f1) * scale[k, 1]
        r[k, 2] = (acc[k, 2] - f2) * scale[k, 2]
        r[k, 3] = (gyr[k, 0] - o0) * scale[k, 3]
        r[k, 4] = (gyr[k, 1] - o1) * scale[k, 4]
        r[k, 5] = (gyr[k, 2] - o2) * scale[k, 5]
        if not with_jacobian:
            continue
        # ∂u/∂(w, x, y, z): rows u0, u1, u2
        du[0, 0] = 2.0 * (qw * ax + qz * ay - qy * az)
        du[0, 1] = 2.0 * (qx * ax + qy * ay + qz * az)
        du[0, 2] = 2.0 * (-qy * ax + qx * ay - qw * az)
        du[0, 3] = 2.0 * (-qz * ax + qw * ay + qx * az)
        du[1, 0] = 2.0 * (-qz * ax + qw * ay + qx * az)
        du[1, 1] = 2.0 * (qy * ax - qx * ay + qw * az)
        du[1, 2] = 2.0 * (qx * ax + qy * ay + qz * az)
        du[1, 3] = 2.0 * (-qw * ax - qz * ay + qy * az)
        du[2, 0] = 2.0 * (qy * ax - qx * ay + qw * az)
        du[2, 1] = 2.0 * (qz * ax - qw * ay - qx * az)
        du[2, 2] = 2.0 * (qw * ax + qz * ay - qy * az)
        du[2, 3] = 2.0 * (qx * ax + qy * ay + qz * az)
        q = (qw, qx, qy, qz)
        f = (f0, f1, f2)
        om = (o0, o1, o2)
        # ∂model/∂q (6, 4) and ∂model/∂q̇ (6, 4): rows f0..f2, ω0..ω2
        for m in range(3):
            for i in range(4):
                dq[m, i] = du[m, i] * inv_n2 - f[m] * 2.0 * q[i] * inv_n2
        # ∂N/∂q: column w = q̇_v; columns x, y, z = −q̇_w I + [q̇_v]× ... (written out)
        dN[0, 0] = dx
        dN[1, 0] = dy
        dN[2, 0] = dz
        dN[0, 1] = -dw
        dN[0, 2] = -dz
        dN[0, 3] = dy
        dN[1, 1] = dz
        dN[1, 2] = -dw
        dN[1, 3] = -dx
        dN[2, 1] = -dy
        dN[2, 2] = dx
        dN[2, 3] = -dw
        dNd[0, 0] = -qx
        dNd[1, 0] = -qy
        dNd[2, 0] = -qz
        dNd[0, 1] = qw
        dNd[0, 2] = qz
        dNd[0, 3] = -qy
        dNd[1, 1] = -qz
        dNd[1, 2] = qw
        dNd[1, 3] = qx
        dNd[2, 1] = qy
        dNd[2, 2] = -qx
        dNd[2, 3] = qw
        for m in range(3):
            for i in range(4):
                dq[3 + m, i] = 2.0 * dN[m, i] * inv_n2 - om[m] * 2.0 * q[i] * inv_n2
                dqd[3 + m, i] = 2.0 * dNd[m, i] * inv_n2
        # ∂f/∂a = Hᵀ/‖q‖²: ∂f_m/∂a_l = H[l, m] / ‖q‖²
        hm[0, 0], hm[0, 1], hm[0, 2] = h00, h01, h02
        hm[1, 0], hm[1, 1], hm[1, 2] = h10, h11, h12
        hm[2, 0], hm[2, 1], hm[2, 2] = h20, h21, h22
        for m in range(6):
            sc = -scale[k, m]
            for j in range(4):
                for l in range(3):
                    J[k, m, 3 * j + l] = sc * w2[k, j] * hm[l, m] * inv_n2 if m < 3 else 0.0
                for i in range(4):
                    J[k, m, 12 + 4 * j + i] = sc * (w0[k, j] * dq[m, i] + w1[k, j] * dqd[m, i])


@njit(cache=True)
def range_rows(x, seg, w0, bias_index, wb, anchor_position, z, inv_std, r, J, with_jacobian, reference_position,
               tdoa):
    """(6-8) / (5-5) of every range. seg (Nr,), w0 (Nr, 4): the position spline's segment and
    weights at the range's time; bias_index (Nr, L) indices in x of the bias parameters the
    range touches, wb (Nr, L) their weights (RIBE: L = 1, weight 1; IBE: 4 local control points
    of b_a(t); a TDOA difference: L = 2, o_B and o_A with 1 and −1); anchor_position (Nr, 3) m;
    z (Nr,) m; tdoa (Nr,) 1 for a TDOA range difference, whose model is less the distance to its
    reference_position (Nr, 3) m, ∂/∂p adding (p − p_A)ᵀ/‖p_A − p‖. Out: r (Nr,), J (Nr, 12 + L)."""
    n_rng = seg.shape[0]
    L = bias_index.shape[1]
    for k in range(n_rng):
        s = seg[k]
        px = py = pz = 0.0
        for j in range(4):
            b = 3 * (s + j)
            px += w0[k, j] * x[b]
            py += w0[k, j] * x[b + 1]
            pz += w0[k, j] * x[b + 2]
        ex = anchor_position[k, 0] - px
        ey = anchor_position[k, 1] - py
        ez = anchor_position[k, 2] - pz
        rho = math.sqrt(ex * ex + ey * ey + ez * ez)
        rho_a = 0.0
        difference = tdoa[k] != 0.0
        if difference:
            fx = reference_position[k, 0] - px
            fy = reference_position[k, 1] - py
            fz = reference_position[k, 2] - pz
            rho_a = math.sqrt(fx * fx + fy * fy + fz * fz)
            rho = rho - rho_a
        bias = 0.0
        for l in range(L):
            bias += wb[k, l] * x[bias_index[k, l]]
        r[k] = (z[k] - rho - bias) * inv_std
        if not with_jacobian:
            continue
        g = inv_std / (rho + rho_a if difference else rho)
        for j in range(4):
            J[k, 3 * j] = g * w0[k, j] * ex
            J[k, 3 * j + 1] = g * w0[k, j] * ey
            J[k, 3 * j + 2] = g * w0[k, j] * ez
        if difference:
            h = inv_std / rho_a
            for j in range(4):
                J[k, 3 * j] -= h * w0[k, j] * fx
                J[k, 3 * j + 1] -= h * w0[k, j] * fy
                J[k, 3 * j + 2] -= h * w0[k, j] * fz
        for l in range(L):
            J[k, 12 + l] = -inv_std * wb[k, l]


@njit(cache=True)
def baro_rows(x, seg, w0, o_bar, z, inv_std, r, J, with_jacobian):
    """(5-6) of every barometer sample: r (Nz,), J (Nz, 5) over (z of the 4 control points, o_bar)."""
    for k in range(seg.shape[0]):
        s = seg[k]
        pz = 0.0
        for j in range(4):
            pz += w0[k, j] * x[3 * (s + j) + 2]
        r[k] = (z[k] - pz - x[o_bar]) * inv_std
        if with_jacobian:
            for j in range(4):
                J[k, j] = -inv_std * w0[k, j]
            J[k, 4] = -inv_std


@njit(cache=True)
def _huber(r, k):
    """(ρ(r), IRLS weight ρ'(r)/r) of the Huber loss (``map_problem.huber_cost``/``huber_weight``)."""
    if k <= 0.0:
        return 0.5 * r * r, 1.0
    a = abs(r)
    if a <= k:
        return 0.5 * r * r, 1.0
    return k * a - 0.5 * k * k, k / max(a, 1e-300)


@njit(cache=True)
def _add_block(H, g, cols, Jk, rk, weight):
    """H[cols, cols] += weight JkᵀJk, g[cols] += weight Jkᵀrk for one residual block (rows of Jk)."""
    rows, ncol = Jk.shape
    for a in range(ncol):
        ca = cols[a]
        ga = 0.0
        for m in range(rows):
            ga += Jk[m, a] * rk[m]
        g[ca] += weight * ga
        for b in range(a, ncol):
            h = 0.0
            for m in range(rows):
                h += Jk[m, a] * Jk[m, b]
            h *= weight
            H[ca, cols[b]] += h
            if b != a:
                H[cols[b], ca] += h


@njit(cache=True)
def _norm_and_priors(x, K, cq0, norm_weight, prior_weight, bias_start, bias_count, bias_mean, bias_weight,
                     pos, H, g, with_jacobian):
    """The quaternion norm rows ‖c_k‖² − 1, the attitude prior c_k − c_k⁰ and the range-bias prior
    (x_b − mean)·w: their cost ½‖r‖², and (if with_jacobian) their part of H and g (parameter i
    at row and column pos[i])."""
    cost = 0.0
    oq = 3 * K
    for k in range(K):
        c = oq + 4 * k
        n2 = x[c] * x[c] + x[c + 1] * x[c + 1] + x[c + 2] * x[c + 2] + x[c + 3] * x[c + 3]
        rn = (n2 - 1.0) * norm_weight
        cost += 0.5 * rn * rn
        for i in range(4):
            rp = (x[c + i] - cq0[k, i]) * prior_weight
            cost += 0.5 * rp * rp
            if with_jacobian:
                a = pos[c + i]
                g[a] += 2.0 * norm_weight * x[c + i] * rn + prior_weight * rp
                H[a, a] += prior_weight * prior_weight
                for i2 in range(4):
                    H[a, pos[c + i2]] += 4.0 * norm_weight * norm_weight * x[c + i] * x[c + i2]
    for l in range(bias_count):
        rb = (x[bias_start + l] - bias_mean[l]) * bias_weight
        cost += 0.5 * rb * rb
        if with_jacobian:
            a = pos[bias_start + l]
            g[a] += bias_weight * rb
            H[a, a] += bias_weight * bias_weight
    return cost


@njit(cache=True)
def _evaluate(x, K, imu, rng, bar, priors, pos, H, g, with_jacobian):
    """Cost ½‖r‖² (ranges through the Huber loss) at x; with_jacobian: also H += JᵀWJ, g += JᵀWr,
    parameter i at row and column pos[i] of H and g (``ArrowSolver``'s order). The rows' tables
    as tuples: imu (segment, w0, w1, w2, acc, gyr, scale), rng (segment, w0, bias_index, wb,
    anchor_position, z, inv_uwb, robust_scale, reference_position, tdoa), bar (segment, w0, o_bar, z, inv_bar), priors
    (cq0, norm_weight, prior_weight, bias_start, bias_count, bias_mean, bias_weight)."""
    imu_seg, imu_w0, imu_w1, imu_w2, acc, gyr, imu_scale = imu
    rng_seg, rng_w0, rng_bias_index, rng_wb, rng_anchor_position, rng_z, inv_uwb, robust_scale, rng_ref, rng_tdoa = rng
    bar_seg, bar_w0, o_bar, bar_z, inv_bar = bar
    cq0, norm_weight, prior_weight, bias_start, bias_count, bias_mean, bias_weight = priors
    n_imu = imu_seg.shape[0]
    n_rng = rng_seg.shape[0]
    n_bar = bar_seg.shape[0]
    L = rng_bias_index.shape[1]
    r_imu = np.empty((n_imu, 6))
    J_imu = np.empty((n_imu if with_jacobian else 0, 6, 28))
    imu_rows(x, K, imu_seg, imu_w0, imu_w1, imu_w2, acc, gyr, imu_scale, r_imu, J_imu, with_jacobian)
    r_rng = np.empty(n_rng)
    J_rng = np.empty((n_rng if with_jacobian else 0, 12 + L))
    range_rows(x, rng_seg, rng_w0, rng_bias_index, rng_wb, rng_anchor_position, rng_z, inv_uwb, r_rng, J_rng,
               with_jacobian, rng_ref, rng_tdoa)
    r_bar = np.empty(n_bar)
    J_bar = np.empty((n_bar if with_jacobian else 0, 5))
    baro_rows(x, bar_seg, bar_w0, o_bar, bar_z, inv_bar, r_bar, J_bar, with_jacobian)
    cost = 0.0
    for k in range(n_imu):
        for m in range(6):
            cost += 0.5 * r_imu[k, m] * r_imu[k, m]
    for k in range(n_bar):
        cost += 0.5 * r_bar[k] * r_bar[k]
    for k in range(n_rng):
        rho, _ = _huber(r_rng[k], robust_scale)
        cost += rho
    cost += _norm_and_priors(x, K, cq0, norm_weight, prior_weight, bias_start, bias_count, bias_mean, bias_weight,
                             pos, H, g, with_jacobian)
    if not with_jacobian:
        return cost
    # the IMU rows segment by segment (the samples are in time order, so a segment's rows are
    # consecutive): one BLAS product JₛᵀJₛ (28, 28) per segment, scattered into H
    oq = 3 * K
    cols = np.empty(28, np.int64)
    start = 0
    while start < n_imu:
        s = imu_seg[start]
        end = start + 1
        while end < n_imu and imu_seg[end] == s:
            end += 1
        Js = J_imu[start:end].reshape((6 * (end - start), 28))
        rs = r_imu[start:end].reshape(6 * (end - start))
        Hs = np.dot(Js.T, Js)
        gs = np.dot(Js.T, rs)
        for j in range(4):
            for l in range(3):
                cols[3 * j + l] = pos[3 * (s + j) + l]
            for i in range(4):
                cols[12 + 4 * j + i] = pos[oq + 4 * (s + j) + i]
        for a in range(28):
            g[cols[a]] += gs[a]
            for b in range(28):
                H[cols[a], cols[b]] += Hs[a, b]
        start = end
    # the ranges: consecutive ranges of one segment share its 12 position columns, so each run
    # of equal segments becomes one dense block over (those 12, every bias parameter), rows
    # scaled by √w (IRLS), whose BLAS product JₛᵀJₛ is scattered into H once
    nbias = bias_count
    size = 12 + nbias
    cols_r = np.empty(size, np.int64)
    for l in range(nbias):
        cols_r[12 + l] = pos[bias_start + l]
    k = 0
    while k < n_rng:
        s = rng_seg[k]
        end = k + 1
        while end < n_rng and rng_seg[end] == s:
            end += 1
        Js = np.zeros((end - k, size))
        rs = np.empty(end - k)
        for m in range(k, end):
            _, w = _huber(r_rng[m], robust_scale)
            sw = math.sqrt(w)
            for a in range(12):
                Js[m - k, a] = sw * J_rng[m, a]
            for l in range(L):
                Js[m - k, 12 + rng_bias_index[m, l] - bias_start] += sw * J_rng[m, 12 + l]
            rs[m - k] = sw * r_rng[m]
        Hs = np.dot(Js.T, Js)
        gs = np.dot(Js.T, rs)
        for j in range(4):
            for l in range(3):
                cols_r[3 * j + l] = pos[3 * (s + j) + l]
        for a in range(size):
            g[cols_r[a]] += gs[a]
            for b in range(size):
                if Hs[a, b] != 0.0:
                    H[cols_r[a], cols_r[b]] += Hs[a, b]
        k = end
    cols_b = np.empty(5, np.int64)
    Jb = np.empty((1, 5))
    rk = np.empty(1)
    for k in range(n_bar):
        s = bar_seg[k]
        for j in range(4):
            cols_b[j] = pos[3 * (s + j) + 2]
        cols_b[4] = pos[o_bar]
        Jb[0, :] = J_bar[k]
        rk[0] = r_bar[k]
        _add_block(H, g, cols_b, Jb, rk, 1.0)
    return cost


class CompiledProblem:
    """The arrays of one ``map_problem._Assembler`` (with its ``cq0`` set) laid out for the kernels:
    ``cost(x)`` — the MAP's ½‖r‖², the ranges' through the Huber loss — and
    ``normal_equations(x)`` → (H = JᵀWJ (n, n), g = JᵀWr (n,), cost), W the ranges' IRLS weights
    (identity for least squares). Equal to rounding to the autodiff assembler's ``cost`` and to
    JᵀWJ, JᵀWr from its ``linearize`` (tests/test_map_jacobians.py)."""

    def __init__(self, asm):
        f64 = lambda a: np.ascontiguousarray(np.asarray(a, dtype=np.float64))
        i64 = lambda a: np.ascontiguousarray(np.asarray(a, dtype=np.int64))
        w0, w1, w2, acc, gyr = (f64(a) for a in asm.imu)
        rw0, rwb, ranchor, rz, rref, rtdoa = (f64(a) for a in asm.rng)
        bw0, bz = (f64(a) for a in asm.bar)
        self.n = asm.n
        bias_index = asm.o_uwb + i64(asm.rng_bias_idx).reshape(len(asm.rng_i), -1)
        self._args = (asm.K, (i64(asm.imu_i), w0, w1, w2, acc, gyr, f64(asm.imu_scale)),
                      (i64(asm.rng_i), rw0, bias_index, f64(rwb.reshape(bias_index.shape)), ranchor, rz,
                       float(asm.inv_uwb), float(asm.robust_scale), rref, rtdoa),
                      (i64(asm.bar_i), bw0, int(asm.o_bar), bz, float(asm.inv_bar)),
                      (f64(np.asarray(asm.cq0)), float(asm.norm_w), float(asm.prior_w), int(asm.o_uwb),
                       int(asm.A * asm.L), f64(asm.offset_prior_mean), float(asm.offset_prior_w)))
        self.order = solver_order(asm.K, asm.n)
        self._pos = np.empty(asm.n, np.int64)
        self._pos[self.order] = np.arange(asm.n)
        self._no_H = np.empty((0, 0))
        self._no_g = np.empty(0)
        # the quadratic priors on the dense parameters [range bias, o_bar] (map_problem.arrow_prior_rows)
        S, self._arrow_mean = asm.arrow_rows, asm.arrow_mean
        self._arrow_start = asm.o_uwb
        self._arrow_info = S.T @ S if S.shape[0] else None
        self._arrow_pos = self._pos[asm.o_uwb:]

    def _arrow_cost(self, x) -> float:
        if self._arrow_info is None:
            return 0.0
        d = x[self._arrow_start:] - self._arrow_mean
        return 0.5 * float(d @ self._arrow_info @ d)

    def residuals(self, x):
        """Whitened residuals at x (n,): imu (Ni, 6), range (Nr,), baro (Nz,) — before any Huber weight."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        K, (imu_seg, w0, w1, w2, acc, gyr, scale), (rng_seg, rw0, bias_index, rwb, ranchor, rz, inv_uwb, _, rref, rtdoa), \
            (bar_seg, bw0, o_bar, bz, inv_bar), _ = self._args
        r_imu, r_rng, r_bar = np.empty((imu_seg.size, 6)), np.empty(rng_seg.size), np.empty(bar_seg.size)
        imu_rows(x, K, imu_seg, w0, w1, w2, acc, gyr, scale, r_imu, np.empty((0, 6, 28)), False)
        range_rows(x, rng_seg, rw0, bias_index, rwb, ranchor, rz, inv_uwb, r_rng, np.empty((0, 12 + rwb.shape[1])), False,
                   rref, rtdoa)
        baro_rows(x, bar_seg, bw0, o_bar, bz, inv_bar, r_bar, np.empty((0, 5)), False)
        return r_imu, r_rng, r_bar

    def cost(self, x) -> float:
        """½‖r‖² at x (n,), the ranges' terms through the Huber loss."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        return float(_evaluate(x, *self._args, self._pos, self._no_H, self._no_g, False)) + self._arrow_cost(x)

    def normal_equations(self, x):
        """(H (n, n), g (n,), cost) of the Gauss–Newton (IRLS) linearisation at x (n,), rows and
        columns in ``self.order`` (H = (JᵀWJ)[order][:, order], g = (JᵀWr)[order])."""
        H = np.zeros((self.n, self.n))
        g = np.zeros(self.n)
        x = np.ascontiguousarray(x, dtype=np.float64)
        cost = _evaluate(x, *self._args, self._pos, H, g, True)
        if self._arrow_info is not None:
            i = self._arrow_pos
            H[np.ix_(i, i)] += self._arrow_info
            g[i] += self._arrow_info @ (x[self._arrow_start:] - self._arrow_mean)
        return H, g, float(cost) + self._arrow_cost(x)


# ---------------------------------------------------------------------- the normal equations' solve
@njit(cache=True)
def _arrow_cholesky(M, nb, w):
    """In-place Cholesky M = L Lᵀ (lower triangle of M overwritten by L) of a symmetric matrix
    (n, n) whose leading nb × nb block is banded with half-bandwidth w; the trailing n − nb rows
    and columns (the 'arrow') are dense. Work O(nb·w² + nb·w·(n − nb) + (n − nb)³), not O(n³).
    Returns False (M partly overwritten) if a pivot is not positive."""
    n = M.shape[0]
    for j in range(n):
        lo = max(0, j - w) if j < nb else 0
        s = M[j, j]
        for k in range(lo, j):
            s -= M[j, k] * M[j, k]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        M[j, j] = d
        # rows i > j with a non-zero L[i, j]: within the band, then every arrow row
        hi = min(nb, j + w + 1) if j < nb else j + 1
        for i in range(j + 1, hi):
            s = M[i, j]
            for k in range(max(lo, i - w), j):
                s -= M[i, k] * M[j, k]
            M[i, j] = s / d
        for i in range(max(j + 1, nb), n):
            s = M[i, j]
            for k in range(lo, j):
                s -= M[i, k] * M[j, k]
            M[i, j] = s / d
    return True


@njit(cache=True)
def _arrow_solve(L, nb, w, B):
    """Solve (L Lᵀ) X = B in place, B (n, r), L from ``_arrow_cholesky``."""
    n = L.shape[0]
    r = B.shape[1]
    for c in range(r):
        for i in range(n):                      # L y = b
            lo = max(0, i - w) if i < nb else 0
            s = B[i, c]
            for k in range(lo, i):
                s -= L[i, k] * B[k, c]
            B[i, c] = s / L[i, i]
        for i in range(n - 1, -1, -1):          # Lᵀ x = y
            s = B[i, c]
            hi = min(nb, i + w + 1) if i < nb else i + 1
            for k in range(i + 1, hi):
                s -= L[k, i] * B[k, c]
            for k in range(max(i + 1, nb), n):
                s -= L[k, i] * B[k, c]
            B[i, c] = s / L[i, i]


#: half-bandwidth of the control points' block of H in ``solver_order``: a residual touches 4
#: consecutive control points of 7 parameters each
BANDWIDTH = 7 * 4 - 1


def solver_order(K: int, n: int) -> np.ndarray:
    """The order (n,) of the parameters in which H is banded plus an arrow: the control points
    interleaved, [c_p,k (3), c_q,k (4)] for k = 0…K−1, then the range-bias parameters and o_bar
    (x's own order is [c_p (3K), c_q (4K), bias, o_bar])."""
    k = np.arange(K)
    points = np.column_stack([3 * k, 3 * k + 1, 3 * k + 2, 3 * K + 4 * k, 3 * K + 4 * k + 1,
                              3 * K + 4 * k + 2, 3 * K + 4 * k + 3]).ravel()
    return np.concatenate([points, np.arange(7 * K, n)]).astype(np.int64)


def solve_arrow(M, b, K: int, add_diagonal=None):
    """x with M x = b for M (n, n) symmetric positive definite in ``solver_order`` (its first 7K
    rows and columns banded with half-bandwidth ``BANDWIDTH``, the rest dense), b (n,) or (n, r).
    A banded-plus-arrow Cholesky: O(7K·27² + 7K·27·m + m³) for m = n − 7K arrow rows, against
    O(n³) for a dense LU (docs/benchmarks.md has both timed). add_diagonal (n,): solve (M + diag(it)) x
    = b instead (Levenberg–Marquardt's damping) without forming that matrix. Where a pivot is not
    positive it falls back to ``np.linalg.solve`` (its result, or its LinAlgError)."""
    b = np.asarray(b, dtype=np.float64)
    L = np.array(M, dtype=np.float64, order="C")
    if add_diagonal is not None:
        L[np.diag_indices_from(L)] += add_diagonal
    if not _arrow_cholesky(L, 7 * K, BANDWIDTH):
        return np.linalg.solve(M if add_diagonal is None else M + np.diag(add_diagonal), b)
    x = np.array(b.reshape(b.shape[0], -1), order="C")
    _arrow_solve(L, 7 * K, BANDWIDTH, x)
    return x.reshape(b.shape)
