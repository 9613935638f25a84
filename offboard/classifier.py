"""Reliable-range classifier of the RIBE framework, thesis chapter 6 "Classifier", (6-2)–(6-6).

A lap's UWB ranges Z_uwb(j), sorted by time, are cut into consecutive subsequences of N_a
ranges (6-2), N_a = A the number of anchors (round robin: one range per anchor). Per
subsequence n, every combination C^i of N_rel of its N_a ranges (N_c = C(N_a, N_rel), 21 for the
thesis's 5 of 7, 6-1-1) gets a least-squares position estimate, fused with the barometer samples
l ∈ Z_bar(j),n that lie within the time the subsequence spans, and its residual (6-4)/(6-5)

    r^i_n = min_p  Σ_{k∈C^i} (z_k − ‖a_k − p‖)² / Σ_uwb  +  Σ_l (z_l − o_bar − p_z)² / Σ_bar,

dimensionless (divided by the variances Σ_uwb = uwb_std², Σ_bar = baro_std²); o_bar is the
barometer offset the spline MAP estimator of the previous lap provides. The combination with the
lowest residual is reliable (6-3); the union over subsequences is Z_uwb,rel(j) and the rest,
together with the ranges of the last incomplete subsequence, is Z_uwb,unrel(j) (6-6).

Additions to the thesis, all optional and documented where they act:

* Motion compensation. With ``velocity`` v_n (S, 3) m/s given, the position at range k is
  modelled as p + v_n (t_k − t_mid,n) and at barometer sample l as p_z + v_n,z (t_l − t_mid,n),
  t_mid,n = (t_first + t_last)/2 of the subsequence; p is then the position at t_mid,n. A
  7-range subsequence at 200 Hz spans 30 ms, i.e. ±2 cm at 1.5 m/s, not negligible against
  σ_uwb = 5 cm. In the range term this is the same as moving the anchors to a_k − v_n (t_k − t_mid).
* The LS is over measurements, not anchors: a subsequence of an irregular log that holds the
  same anchor twice still has N_a measurements and C(N_a, N_rel) combinations of them.
* Initial guess: the caller's (S, 3) positions (e.g. the onboard estimate at t_mid) or, if none,
  a closed-form linear multilateration on all N_a ranges of the subsequence (the range equations
  minus their mean, rows scaled to ≈ σ_uwb noise, the barometer mean as an extra row, and a
  1e-6-of-trace Tikhonov pull to the anchor centroid + 1 m up so that coplanar anchors without
  barometer stay solvable).

All S × N_c problems are solved at once (``_gauss_newton``): per iteration the stacked 3×3
Gauss–Newton normal equations J^T W J, the exact Hessian (J^T W J minus the range-curvature
term), shifted to positive definite where it is not, a Levenberg term 1e-9·trace(J^T W J) for
safety, one ``np.linalg.solve`` on the stack, and a vectorised backtracking line search; at most
``iterations`` iterations, problems freeze once their step is below 1e-12 m. The exact-Hessian
step is needed: plain Gauss–Newton converges slowly on the problems whose chosen ranges nearly
agree and leaves many unconverged after a few iterations (see ``_gauss_newton``). Memory is bounded by solving blocks of
subsequences (one block for A = 7; several only for large C(A, N_rel)). The loops are over
iterations, line-search scales and blocks, never over subsequences or combinations. Its time
per lap is in docs/benchmarks.md (``benchmarks/offboard.py``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from itertools import combinations
from math import comb

import numpy as np
from numba import njit

__all__ = ["Classification", "classify_reliable", "subsequence_mid_times", "combination_table"]

#: Levenberg damping as a fraction of trace(J^T W J) (safety only: keeps the 3x3 solve regular)
_DAMPING = 1e-9
#: absolute damping floor, 1/m², for a problem with no information at all (all-zero J)
_DAMPING_FLOOR = 1e-12
#: a problem stops iterating once its accepted step is shorter than this, m
_STEP_TOL = 1e-12
#: largest number of float64 elements of one block's (block·C, N_rel, 3) anchor table
_BLOCK_ELEMENTS = 1_000_000


@dataclass
class Classification:
    """Result of ``classify_reliable`` for one lap.

    reliable:     (Nr,) bool, per range in the input (log) order: in Z_uwb,rel(j) (6-6).
    subsequence:  (Nr,) int, index n ∈ [0, S) of the subsequence (6-2) each range belongs to,
                  −1 for the ranges of the last, incomplete subsequence (never reliable).
    residual:     (S,) lowest residual r^i_n (6-3)/(6-4) per subsequence, dimensionless.
    position:     (S, 3) LS position of the chosen combination, m (at t_mid with motion
                  compensation).
    diagnostics:  dict: ``n_subsequences``, ``n_combinations``, ``n_reliable``, ``n_unclassified``
                  (ints), ``n_baro`` (S,) int barometer samples per subsequence,
                  ``combinations`` (C, N_rel) int index table into a subsequence's time-sorted
                  ranges, ``chosen`` (S,) int row of that table, ``last_step_m`` (float, m, the
                  largest step of the last iteration), ``n_unconverged`` (int, problems whose
                  last step exceeded 1e-6 m: raise ``iterations`` if it matters); with
                  ``los``: ``precision`` = P(LOS | reliable)
                  and ``recall`` = P(reliable | LOS) over the classified ranges (floats, NaN when
                  the denominator is empty); with ``return_all``: ``residual_all`` (S, C) and
                  ``position_all`` (S, C, 3).
    """

    reliable: np.ndarray
    subsequence: np.ndarray
    residual: np.ndarray
    position: np.ndarray
    diagnostics: dict = field(default_factory=dict)


def combination_table(n_measurements: int, n_reliable: int) -> np.ndarray:
    """All C(n_measurements, n_reliable) combinations (``itertools.combinations`` order) as an
    int index table of shape (C, n_reliable)."""
    table = np.array(list(combinations(range(n_measurements), n_reliable)), dtype=np.intp)
    return table.reshape(comb(n_measurements, n_reliable), n_reliable)


def subsequence_mid_times(range_time, n_anchors: int) -> np.ndarray:
    """Mid times t_mid,n = (t_first + t_last)/2, s, of the S = Nr // n_anchors complete
    subsequences (6-2) of a lap's ranges (range_time (Nr,), s, any order): where a caller
    evaluates its onboard estimate for ``initial_position`` and ``velocity`` (S, 3)."""
    t = np.sort(np.asarray(range_time, dtype=np.float64).ravel(), kind="stable")
    n_anchors = int(n_anchors)
    s = t.size // n_anchors
    t = t[: s * n_anchors].reshape(s, n_anchors)
    return 0.5 * (t[:, 0] + t[:, -1])


def _finite_1d(name, values, n=None):
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{name} has {arr.shape[0]} entries, expected {n}")
    bad = ~np.isfinite(arr)
    if bad.any():
        raise ValueError(f"{name} contains {int(bad.sum())} non-finite value(s) (NaN or inf), "
                         f"first at index {int(np.flatnonzero(bad)[0])}")
    return arr


def _per_subsequence(name, values, s):
    if values is None:
        return None
    arr = np.asarray(values, dtype=np.float64)
    if arr.shape != (s, 3):
        raise ValueError(f"{name} must have shape (S, 3) = ({s}, 3), one row per complete "
                         f"subsequence, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains non-finite values (NaN or inf)")
    return arr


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


def classify_reliable(range_time, range_anchor, ranges, anchors, n_reliable=5, *,
                      baro_time=None, baro_altitude=None, baro_offset=0.0,
                      uwb_std=0.05, baro_std=0.44, initial_position=None, velocity=None,
                      iterations=6, los=None, return_all=False) -> Classification:
    """Label each range of a lap reliable or not, (6-2)–(6-6).

    range_time (Nr,) s, range_anchor (Nr,) int in [0, A), ranges (Nr,) m: the lap's ranges in
    any order and at any rate. anchors (A, 3) m, A ≥ 4 (the subsequence length N_a = A).
    n_reliable: N_rel, 3 ≤ N_rel < A (thesis: 5 of 7). baro_time (Nb,) s, baro_altitude (Nb,) m
    and baro_offset (m, subtracted: z_l − o_bar) for the barometer term of (6-5); without them,
    or for a subsequence with no sample in [t_first, t_last], that term is absent.
    uwb_std, baro_std: σ_uwb, σ_bar, m (Σ = σ²). initial_position (S, 3) m: start of the
    iterations per complete subsequence (e.g. the onboard estimate at the times
    ``subsequence_mid_times`` gives), else a linear multilateration (module doc).
    velocity (S, 3) m/s: motion compensation about t_mid (an addition to (6-5), module doc).
    iterations: most (modified) Newton iterations per problem (``_gauss_newton``).
    los (Nr,) bool: line-of-sight truth, for the precision/recall diagnostics.
    return_all: also return every combination's residual and position in ``diagnostics``.

    Ranges are stably sorted by time (ties keep the input order); the results are mapped back
    to the input order. Raises ValueError for non-finite inputs, mismatched shapes, anchor ids
    out of range and N_rel outside [3, A).
    """
    anchors = np.asarray(anchors, dtype=np.float64)
    if anchors.ndim != 2 or anchors.shape[1] != 3:
        raise ValueError(f"anchors must have shape (A, 3), got {anchors.shape}")
    if not np.isfinite(anchors).all():
        raise ValueError("anchors contain non-finite values (NaN or inf)")
    n_anchor = anchors.shape[0]
    if n_anchor < 4:
        raise ValueError(f"the classifier needs at least 4 anchors, got {n_anchor}")
    if int(n_reliable) != n_reliable:
        raise ValueError(f"n_reliable must be an integer, got {n_reliable!r}")
    n_rel = int(n_reliable)
    if n_rel < 3:
        raise ValueError(f"n_reliable must be >= 3 (a 3-D position needs 3 ranges), got {n_rel}")
    if n_rel >= n_anchor:
        raise ValueError(f"n_reliable must be < the number of anchors N_a = {n_anchor} "
                         f"(otherwise nothing is classified), got {n_rel}")
    if not (np.isfinite(uwb_std) and uwb_std > 0 and np.isfinite(baro_std) and baro_std > 0):
        raise ValueError(f"uwb_std and baro_std must be positive, got {uwb_std}, {baro_std}")
    if not np.isfinite(baro_offset):
        raise ValueError(f"baro_offset must be finite, got {baro_offset}")
    if int(iterations) != iterations or iterations < 0:
        raise ValueError(f"iterations must be a non-negative integer, got {iterations!r}")

    t = _finite_1d("range_time", range_time)
    nr = t.shape[0]
    z = _finite_1d("ranges", ranges, nr)
    ids = np.asarray(range_anchor)
    if ids.shape != (nr,):
        raise ValueError(f"range_anchor must have shape ({nr},), got {ids.shape}")
    if not np.issubdtype(ids.dtype, np.integer):
        idf = np.asarray(ids, dtype=np.float64)
        if not (np.isfinite(idf).all() and np.all(idf == np.round(idf))):
            raise ValueError("range_anchor must hold integer anchor ids")
        ids = idf.astype(np.intp)
    if nr and (ids.min() < 0 or ids.max() >= n_anchor):
        raise ValueError(f"range_anchor holds ids outside [0, {n_anchor})")
    if los is not None:
        los = np.asarray(los, dtype=bool)
        if los.shape != (nr,):
            raise ValueError(f"los must have shape ({nr},), got {los.shape}")
    if (baro_time is None) != (baro_altitude is None):
        raise ValueError("baro_time and baro_altitude must be given together")
    if baro_time is not None:
        bt = _finite_1d("baro_time", baro_time)
        ba = _finite_1d("baro_altitude", baro_altitude, bt.shape[0])
        border = np.argsort(bt, kind="stable")
        bt, ba = bt[border], ba[border] - baro_offset
    else:
        bt = ba = np.zeros(0)

    # (6-2): time-sorted consecutive subsequences of N_a = A ranges
    table = combination_table(n_anchor, n_rel)
    n_comb = table.shape[0]
    order = np.argsort(t, kind="stable")
    s = nr // n_anchor
    idx = order[: s * n_anchor].reshape(s, n_anchor)         # (S, A) input indices
    p0 = _per_subsequence("initial_position", initial_position, s)
    vel = _per_subsequence("velocity", velocity, s)

    ts = t[idx]                                              # (S, A) s
    zs = z[idx]                                              # (S, A) m
    a = anchors[ids[idx]]                                    # (S, A, 3) m
    t_mid = 0.5 * (ts[:, 0] + ts[:, -1]) if s else np.zeros(0)
    if vel is not None:              # p + v (t_k − t_mid) in the range term ⇔ a_k − v (t_k − t_mid)
        a = a - vel[:, None, :] * (ts - t_mid[:, None])[..., None]

    # barometer samples in [t_first, t_last] of each subsequence, padded to (S, L)
    lo = np.searchsorted(bt, ts[:, 0], side="left") if s else np.zeros(0, np.intp)
    hi = np.searchsorted(bt, ts[:, -1], side="right") if s else np.zeros(0, np.intp)
    nb = (hi - lo).astype(np.intp)
    width = int(nb.max()) if s else 0
    if width:
        cols = lo[:, None] + np.arange(width)[None, :]
        mask = np.arange(width)[None, :] < nb[:, None]
        cols = np.where(mask, cols, 0)
        y = ba[cols]
        if vel is not None:
            y = y - vel[:, 2:3] * (bt[cols] - t_mid[:, None])
        y = np.where(mask, y, 0.0)
        ybar = y.sum(axis=1) / np.maximum(nb, 1)
        scatter = np.where(mask, (y - ybar[:, None]) ** 2, 0.0).sum(axis=1)
    else:
        ybar = np.zeros(s)
        scatter = np.zeros(s)
    nbf = nb.astype(np.float64)

    if p0 is None:
        p0 = _linear_start(a, zs, nbf, ybar, uwb_std, baro_std) if s else np.zeros((0, 3))

    # (6-4)/(6-5) for all S × C problems, in blocks of subsequences to bound memory
    block = max(1, _BLOCK_ELEMENTS // (n_comb * n_rel * 3))
    pos_all = np.empty((s, n_comb, 3))
    res_all = np.empty((s, n_comb))
    last, unconverged = 0.0, 0
    for b0 in range(0, s, block):
        sl = slice(b0, min(s, b0 + block))
        pos_all[sl], res_all[sl], step, n_unc = _gauss_newton(
            a[sl], zs[sl], table, nbf[sl], ybar[sl], scatter[sl], p0[sl],
            uwb_std, baro_std, int(iterations))
        last, unconverged = max(last, step), unconverged + n_unc

    # (6-3): lowest residual per subsequence; (6-6): union over subsequences
    chosen = np.argmin(res_all, axis=1) if s else np.zeros(0, np.intp)
    rows = np.arange(s)
    mask_sorted = np.zeros((s, n_anchor), dtype=bool)
    mask_sorted[rows[:, None], table[chosen]] = True
    reliable = np.zeros(nr, dtype=bool)
    reliable[idx] = mask_sorted
    subsequence = np.full(nr, -1, dtype=np.intp)
    subsequence[idx] = rows[:, None]

    diagnostics = {
        "n_subsequences": int(s),
        "n_combinations": int(n_comb),
        "n_reliable": int(reliable.sum()),
        "n_unclassified": int(nr - s * n_anchor),
        "n_baro": nb,
        "combinations": table,
        "chosen": chosen,
        "last_step_m": float(last),
        "n_unconverged": int(unconverged),
    }
    if los is not None:
        classified = subsequence >= 0
        tp = np.count_nonzero(reliable & los & classified)
        n_rel_total = np.count_nonzero(reliable & classified)
        n_los = np.count_nonzero(los & classified)
        diagnostics["precision"] = float(tp / n_rel_total) if n_rel_total else float("nan")
        diagnostics["recall"] = float(tp / n_los) if n_los else float("nan")
    if return_all:
        diagnostics["residual_all"] = res_all
        diagnostics["position_all"] = pos_all
    return Classification(reliable=reliable, subsequence=subsequence,
                          residual=res_all[rows, chosen], position=pos_all[rows, chosen],
                          diagnostics=diagnostics)
