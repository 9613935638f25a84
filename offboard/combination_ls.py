"""The classifier's least-squares problems (6-4)/(6-5): one position per (subsequence, combination).

For subsequence n and combination C^i of N_rel of its measurements, with anchors a_k (S, M, 3) m
(motion-compensated by the caller), ranges z_k (S, M) m and the subsequence's barometer samples
(count nb, mean ȳ m, scatter Σ_l (y_l − ȳ)² m², offset and motion removed):

    r^i_n = min_p  Σ_{k∈C^i} (z_k − ‖a_k − p‖)² / Σ_uwb  +  Σ_l (y_l − p_z)² / Σ_bar,

dimensionless. ``_linear_start`` gives a closed-form start (S, 3) m from all measurements of each
subsequence; ``_gauss_newton`` returns every problem's minimiser (S, C, 3) m and residual (S, C).

All S × N_c problems are solved at once (``_gauss_newton``): per iteration the stacked 3×3
Gauss–Newton normal equations J^T W J, the exact Hessian (J^T W J minus the range-curvature
term), shifted to positive definite where it is not, a Levenberg term 1e-9·trace(J^T W J) for
safety, one ``np.linalg.solve`` on the stack, and a vectorised backtracking line search; at most
``iterations`` iterations, problems freeze once their step is below 1e-12 m. The exact-Hessian
step is needed: plain Gauss–Newton converges slowly on the problems whose chosen ranges nearly
agree and leaves many unconverged after a few iterations (see ``_gauss_newton``). The loops are
over iterations and line-search scales, never over subsequences or combinations.

``uwb_ibe.offboard.classifier`` cuts a lap into subsequences, calls these in blocks of them and picks
the lowest residual per subsequence (6-3).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

#: Levenberg damping as a fraction of trace(J^T W J) (safety only: keeps the 3x3 solve regular)
_DAMPING = 1e-9
#: absolute damping floor, 1/m², for a problem with no information at all (all-zero J)
_DAMPING_FLOOR = 1e-12
#: a problem stops iterating once its accepted step is shorter than this, m
_STEP_TOL = 1e-12


def _linear_start(a, z, nb, ybar, uwb_std, baro_std):
    """Closed-form multilateration (S, 3), m, from all measurements of each subsequence.

    a (S, M, 3) m (motion-compensated anchors), z (S, M) m, nb (S,) barometer counts, ybar (S,) m
    barometer mean (offset and motion removed). With q = p − ā: 2 (a_k − ā)ᵀ q =
    ‖a_k − ā‖² − z_k² − mean_k(‖a_k − ā‖² − z_k²); row k is divided by 2 max(z_k, 0.1 m) σ_uwb
    so that its noise is ≈ 1, the barometer adds √nb/σ_bar (q_z = ȳ − ā_z).
    """
    centre = a.mean(axis=1)                                  # (S, 3)
    ac = a - centre[:, None, :]                              # (S, M, 3)
    c = np.einsum("smi,smi->sm", ac, ac) - z * z             # (S, M)
    rows = 2.0 * (ac - ac.mean(axis=1, keepdims=True))       # (S, M, 3)
    rhs = c - c.mean(axis=1, keepdims=True)                  # (S, M)
    scale = 1.0 / (2.0 * np.maximum(np.abs(z), 0.1) * uwb_std)
    rows = rows * scale[..., None]
    rhs = rhs * scale
    normal = np.einsum("smi,smj->sij", rows, rows)           # (S, 3, 3)
    vec = np.einsum("smi,sm->si", rows, rhs)                 # (S, 3)
    wb = nb / baro_std ** 2
    normal[:, 2, 2] += wb
    vec[:, 2] += wb * (ybar - centre[:, 2])
    lam = 1e-6 * np.trace(normal, axis1=1, axis2=2) + _DAMPING_FLOOR
    normal += lam[:, None, None] * np.eye(3)
    vec[:, 2] += lam * 1.0                                   # pull to centroid + 1 m up
    q = np.linalg.solve(normal, vec[..., None])[..., 0]
    return centre + q


def _cost(px, py, pz, ax, ay, az, zk, wu, wb, yb):
    """(6-4) without the constant barometer scatter, in components: p (P,) m each, anchors and
    ranges (n, P) m, barometer weight nb/Σ_bar and mean (P,) → (P,)."""
    e = zk - np.sqrt((px - ax) ** 2 + (py - ay) ** 2 + (pz - az) ** 2)
    return wu * np.sum(e * e, axis=0) + wb * (pz - yb) ** 2


def _min_eigenvalue(h00, h11, h22, h01, h02, h12):
    """Smallest eigenvalue of stacked symmetric 3×3 matrices, closed form (trigonometric)."""
    q = (h00 + h11 + h22) / 3.0
    p1 = h01 * h01 + h02 * h02 + h12 * h12
    p = np.sqrt(((h00 - q) ** 2 + (h11 - q) ** 2 + (h22 - q) ** 2 + 2.0 * p1) / 6.0)
    p = np.maximum(p, 1e-300)
    b00, b11, b22 = (h00 - q) / p, (h11 - q) / p, (h22 - q) / p
    b01, b02, b12 = h01 / p, h02 / p, h12 / p
    r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02)
               + b02 * (b01 * b12 - b11 * b02))
    phi = np.arccos(np.clip(r, -1.0, 1.0)) / 3.0
    return q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)


def _gauss_newton(a, z, table, nb, ybar, scatter, p0, uwb_std, baro_std, iterations, compiled=True):
    """Batched (Gauss–)Newton with line search for (6-4)/(6-5) of every (subsequence, combination).

    a (S, M, 3) m, z (S, M) m, table (C, n) int, nb (S,) barometer counts, ybar (S,) m and
    scatter (S,) m² their mean and Σ_l (y_l − ȳ)² (offset and motion removed), p0 (S, 3) m.
    Uses Σ_l (y_l − p_z)² = nb (p_z − ȳ)² + scatter.

    Each iteration builds, for all S × C problems at once, the Gauss–Newton normal matrix
    N = Σ_k u_k u_kᵀ/Σ_uwb + nb/Σ_bar e_z e_zᵀ (u_k = (p − a_k)/d_k, d_k = ‖p − a_k‖) and the
    gradient side g = Σ_k u_k (z_k − d_k)/Σ_uwb + nb (ȳ − p_z)/Σ_bar e_z, then the exact Hessian
    H = N − Σ_k (z_k − d_k)/(d_k Σ_uwb) (I − u_k u_kᵀ), shifted where needed to
    λ_min(H) ≥ 1e-3·tr(N) (modified Newton; plus the 1e-9·tr(N) Levenberg term for safety), and
    solves the stacked 3×3 systems H δ = g with ``np.linalg.solve``. Per problem the first of
    the steps {1, 1/2, …, 1/32}·δ that lowers the cost is taken (else the problem stays put).
    Why not plain Gauss–Newton: on a 7-anchor room geometry with anchors at 0.3–2.8 m and the tag
    at 1.5 m (weak vertical information) and 0.2–0.5 m NLOS biases, 40 % of the 5019 problems of a
    lap had not converged (step > 1e-6 m) after 6 plain GN steps, 2 % after 30 (the GN model is
    wrong for large residuals: linear convergence, or divergence along the flat z-direction);
    this scheme leaves ≈ 0.2 % after 6 iterations from the linear start (≈ 1 % from a start
    0.5 m off), all in NLOS combinations whose residual is far above the chosen one; the chosen
    combinations and the classification were the same as after 60 iterations in every case
    tried. It is a local method: a combination whose cost has several minima
    (biased ranges, weak geometry) gets the minimum reached from the start.

    compiled: run the iterations in ``_newton_kernel`` (one problem at a time, numba; ~10× faster)
    instead of the vectorised numpy loop below, which stays as its reference.

    Returns positions (S, C, 3) m, residuals (S, C) dimensionless, the largest accepted step of
    the last iteration (m) and the number of problems whose last accepted step exceeds 1e-6 m.
    """
    n_sub, c = a.shape[0], table.shape[0]
    shape = (n_sub, c)
    # flat problem axis P = S·C: anchors and ranges (n, P) (sums over n run along rows),
    # barometer weight and mean (P,)
    wu = 1.0 / uwb_std ** 2
    wb = np.repeat(nb / baro_std ** 2, c)
    yb = np.repeat(ybar, c)
    px, py, pz = (np.repeat(p0[:, i], c) for i in range(3))
    if compiled:  # the kernel reads one problem's data contiguously: (P, n), as the gather gives it
        per_problem = [np.ascontiguousarray(a[:, table, i].reshape(n_sub * c, -1)) for i in range(3)]
        per_problem.append(np.ascontiguousarray(z[:, table].reshape(n_sub * c, -1)))
        cost = np.empty(n_sub * c)
        last = np.zeros(n_sub * c)
        _newton_kernel(*per_problem, wu, wb, yb, px, py, pz, cost, last, int(iterations), _STEP_TOL)
        iterations = 0
    else:
        ax, ay, az = (np.ascontiguousarray(a[:, table, i].reshape(n_sub * c, -1).T) for i in range(3))
        zk = np.ascontiguousarray(z[:, table].reshape(n_sub * c, -1).T)
        cost = _cost(px, py, pz, ax, ay, az, zk, wu, wb, yb)
        last = np.zeros(cost.shape)
    scales = 0.5 ** np.arange(6)
    act = np.arange(cost.size)           # problems still moving (frozen once a step < 1e-12 m)
    for _ in range(iterations):
        if not act.size:
            break
        qx, qy, qz = px[act], py[act], pz[act]
        bx, by, bz, zz = ax[:, act], ay[:, act], az[:, act], zk[:, act]
        wbb, ybb = wb[act], yb[act]
        dx, dy, dz = qx - bx, qy - by, qz - bz
        d = np.maximum(np.sqrt(dx * dx + dy * dy + dz * dz), 1e-9)
        ux, uy, uz = dx / d, dy / d, dz / d                  # ∂d_k/∂p
        e = zz - d
        w = wu * e / d
        sw = np.sum(w, axis=0)
        n00, n11, n22 = (wu * np.sum(v * v, axis=0) for v in (ux, uy, uz))
        n01, n02, n12 = (wu * np.sum(v1 * v2, axis=0) for v1, v2 in ((ux, uy), (ux, uz), (uy, uz)))
        n22 = n22 + wbb
        gx, gy, gz = (wu * np.sum(v * e, axis=0) for v in (ux, uy, uz))
        gz = gz + wbb * (ybb - qz)
        tr = n00 + n11 + n22
        # exact Hessian (halved) = N − Σ w_k (I − u_k u_kᵀ)
        h00 = n00 - sw + np.sum(w * ux * ux, axis=0)
        h11 = n11 - sw + np.sum(w * uy * uy, axis=0)
        h22 = n22 - sw + np.sum(w * uz * uz, axis=0)
        h01 = n01 + np.sum(w * ux * uy, axis=0)
        h02 = n02 + np.sum(w * ux * uz, axis=0)
        h12 = n12 + np.sum(w * uy * uz, axis=0)
        lmin = _min_eigenvalue(h00, h11, h22, h01, h02, h12)
        shift = np.maximum(0.0, 1e-3 * tr - lmin) + _DAMPING * tr + _DAMPING_FLOOR
        hess = np.stack([np.stack([h00 + shift, h01, h02], -1),
                         np.stack([h01, h11 + shift, h12], -1),
                         np.stack([h02, h12, h22 + shift], -1)], -2)   # (P', 3, 3)
        step = np.linalg.solve(hess, np.stack([gx, gy, gz], -1)[..., None])[..., 0]
        sx, sy, sz = step[:, 0], step[:, 1], step[:, 2]
        taken = np.zeros(act.size)
        new_cost = cost[act]
        todo = np.arange(act.size)
        for f in scales:                                     # backtracking, on the few left
            cand = _cost(qx[todo] + f * sx[todo], qy[todo] + f * sy[todo],
                         qz[todo] + f * sz[todo], bx[:, todo], by[:, todo], bz[:, todo],
                         zz[:, todo], wu, wbb[todo], ybb[todo])
            ok = cand < new_cost[todo]
            taken[todo[ok]] = f
            new_cost[todo[ok]] = cand[ok]
            todo = todo[~ok]
            if not todo.size:
                break
        px[act], py[act], pz[act] = qx + taken * sx, qy + taken * sy, qz + taken * sz
        cost[act] = new_cost
        moved = taken * np.sqrt(sx * sx + sy * sy + sz * sz)
        last[:] = 0.0
        last[act] = moved
        act = act[moved >= _STEP_TOL]
    res = cost.reshape(shape) + (scatter / baro_std ** 2)[:, None]
    p = np.stack([px, py, pz], axis=-1).reshape(shape + (3,))
    return p, res, float(last.max()) if last.size else 0.0, int(np.count_nonzero(last > 1e-6))


@njit(cache=True)
def _problem_cost(px, py, pz, ax, ay, az, zk, j, wu, wb, yb):
    """``_cost`` of one problem j at (px, py, pz); ax, ay, az, zk (P, n)."""
    c = 0.0
    for k in range(ax.shape[1]):
        e = zk[j, k] - math.sqrt((px - ax[j, k]) ** 2 + (py - ay[j, k]) ** 2 + (pz - az[j, k]) ** 2)
        c += e * e
    return wu * c + wb * (pz - yb) ** 2


@njit(cache=True)
def _newton_kernel(ax, ay, az, zk, wu, wb, yb, px, py, pz, cost, last, iterations, step_tol):
    """``_gauss_newton``'s iterations, one problem at a time (compiled): the same modified Newton
    step (its shift from the smallest eigenvalue, computed only where H − 1e-3·tr(N)·I is not
    positive definite, i.e. where the shift is not just the damping), the same backtracking over
    {1, 1/2, …, 1/32} and the same freezing below ``step_tol``;
    the 3×3 system solved by Cholesky (the shifted Hessian is positive definite) instead of
    LAPACK's LU, so the positions agree to rounding. Anchors and ranges ax, ay, az, zk (P, n)
    (one problem's data contiguous); px, py, pz (P,) the start, updated in place; cost, last (P,)
    out: the final cost and the last accepted step."""
    n = ax.shape[1]
    for j in range(ax.shape[0]):
        qx, qy, qz = px[j], py[j], pz[j]
        cj = _problem_cost(qx, qy, qz, ax, ay, az, zk, j, wu, wb[j], yb[j])
        moved = 0.0
        for _ in range(iterations):
            n00 = n11 = n22 = n01 = n02 = n12 = 0.0
            gx = gy = gz = 0.0
            sw = s00 = s11 = s22 = s01 = s02 = s12 = 0.0
            for k in range(n):
                dx, dy, dz = qx - ax[j, k], qy - ay[j, k], qz - az[j, k]
                d = max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-9)
                ux, uy, uz = dx / d, dy / d, dz / d
                e = zk[j, k] - d
                w = wu * e / d
                sw += w
                n00 += ux * ux
                n11 += uy * uy
                n22 += uz * uz
                n01 += ux * uy
                n02 += ux * uz
                n12 += uy * uz
                gx += ux * e
                gy += uy * e
                gz += uz * e
                s00 += w * ux * ux
                s11 += w * uy * uy
                s22 += w * uz * uz
                s01 += w * ux * uy
                s02 += w * ux * uz
                s12 += w * uy * uz
            n00 *= wu
            n11 *= wu
            n22 = wu * n22 + wb[j]
            n01 *= wu
            n02 *= wu
            n12 *= wu
            gx *= wu
            gy *= wu
            gz = wu * gz + wb[j] * (yb[j] - qz)
            tr = n00 + n11 + n22
            h00 = n00 - sw + s00
            h11 = n11 - sw + s11
            h22 = n22 - sw + s22
            h01 = n01 + s01
            h02 = n02 + s02
            h12 = n12 + s12
            # λ_min ≥ 1e-3·tr(N) needs no shift: H − 1e-3·tr(N)·I positive definite (its Cholesky
            # pivots positive) — the common case — spares the eigenvalue
            c = 1e-3 * tr
            a0 = h00 - c
            pd = a0 > 0.0
            if pd:
                l10 = h01 / a0
                a1 = h11 - c - h01 * l10
                pd = a1 > 0.0
                if pd:
                    m12 = h12 - h02 * l10
                    pd = h22 - c - h02 * h02 / a0 - m12 * m12 / a1 > 0.0
            if pd:
                shift = _DAMPING * tr + _DAMPING_FLOOR
            else:
                # smallest eigenvalue (``_min_eigenvalue``)
                q = (h00 + h11 + h22) / 3.0
                p1 = h01 * h01 + h02 * h02 + h12 * h12
                p = max(math.sqrt(((h00 - q) ** 2 + (h11 - q) ** 2 + (h22 - q) ** 2 + 2.0 * p1) / 6.0), 1e-300)
                b00, b11, b22 = (h00 - q) / p, (h11 - q) / p, (h22 - q) / p
                b01, b02, b12 = h01 / p, h02 / p, h12 / p
                r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02))
                phi = math.acos(min(1.0, max(-1.0, r))) / 3.0
                lmin = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
                shift = max(0.0, 1e-3 * tr - lmin) + _DAMPING * tr + _DAMPING_FLOOR
            h00 += shift
            h11 += shift
            h22 += shift
            # Cholesky of the 3×3 and the two triangular solves
            l00 = math.sqrt(h00)
            l10 = h01 / l00
            l20 = h02 / l00
            l11 = math.sqrt(max(h11 - l10 * l10, 1e-300))
            l21 = (h12 - l20 * l10) / l11
            l22 = math.sqrt(max(h22 - l20 * l20 - l21 * l21, 1e-300))
            y0 = gx / l00
            y1 = (gy - l10 * y0) / l11
            y2 = (gz - l20 * y0 - l21 * y1) / l22
            sz = y2 / l22
            sy = (y1 - l21 * sz) / l11
            sx = (y0 - l10 * sy - l20 * sz) / l00
            taken = 0.0
            f = 1.0
            for _ in range(6):
                cand = _problem_cost(qx + f * sx, qy + f * sy, qz + f * sz, ax, ay, az, zk, j, wu, wb[j], yb[j])
                if cand < cj:
                    taken = f
                    cj = cand
                    break
                f *= 0.5
            qx += taken * sx
            qy += taken * sy
            qz += taken * sz
            moved = taken * math.sqrt(sx * sx + sy * sy + sz * sz)
            if moved < step_tol:
                break
        px[j], py[j], pz[j] = qx, qy, qz
        cost[j] = cj
        last[j] = moved
