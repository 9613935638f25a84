"""Local observability of a lap's MAP (chapters 5 and 6, appendix E's question): its Fisher
information at a given parameter vector, what it can and cannot determine, and how well.

For a lap's ``MapProblem`` (``uwb_ibe.offboard.map_problem``) the whitened residuals r(x) have unit
variance, so the Fisher information of the parameters x = [c_p (3K), c_q (4K), range bias (A·L),
o_bar] at x is

    F(x) = J(x)ᵀ J(x),    J = ∂r/∂x,

the Gauss–Newton matrix of the MAP's cost (the same ``JᵀWJ`` the solver builds, with least-squares
weights and the MAP's priors as the problem has them). At the truth its inverse is the Cramér–Rao
bound of the MAP estimate for small noise: a direction v with vᵀ F v ≈ 0 is one the lap cannot
determine (no solver can), and the predicted covariance F⁻¹ says how far the estimate can be
expected to wander along the weak ones. An estimate that spreads more than F⁻¹ over noise draws
points at the solver, not at the problem (tests/test_observability.py checks the MAP against it).

* ``map_spline`` — the lap's position/quaternion spline as ``solve_map`` makes it (``lap_spline``);
* ``truth_parameters`` — x from sampled trajectories (and a range bias, if known);
* ``fisher_information`` — F (n, n) in x's own order;
* ``weakest_directions`` — the smallest eigenvalues of F (scaled to unit parameter blocks) and what
  each direction moves: the mean position shift, the rotation about the vertical, the biases;
* ``covariance`` — F⁻¹ (pseudo-inverse over the determined subspace, ∞ where undetermined);
* ``range_bias_std`` — the predicted std of each anchor's range bias (b_a(t) for IBE, o_a for RIBE)
  at given times;
* ``range_error_std`` — the predicted std of the range errors e_k = z_k − ‖p_a − p̂(t_k)‖ (2-2)
  that the RLS learns from, from the trajectory's uncertainty alone.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uwb_ibe.offboard.map_jacobians import CompiledProblem
from uwb_ibe.offboard.bspline import UniformCubicBSpline, bias_trajectory_spline
from uwb_ibe.offboard.map_problem import MapProblem, _Assembler
from uwb_ibe.offboard.spline_map import lap_spline

__all__ = ["map_spline", "truth_parameters", "fisher_information", "covariance", "Direction",
           "weakest_directions", "range_bias_std", "range_error_std", "range_error_gradient", "parameter_blocks",
           "bias_width"]


#: the position/quaternion spline ``solve_map`` builds for a problem (``spline_map.lap_spline``)
map_spline = lap_spline


def _assembler(problem: MapProblem, spline: UniformCubicBSpline, x) -> _Assembler:
    asm = _Assembler(spline, problem)
    K = asm.K
    asm.cq0 = np.asarray(x[3 * K: 7 * K], dtype=np.float64).reshape(K, 4).copy()  # an attitude prior centred on x
    return asm


def bias_width(problem: MapProblem) -> int:
    """L, the range-bias parameters per anchor: 1 (offsets), N_c (bias trajectories) or N_b (regressors)."""
    if problem.bias_regressors is not None:
        return int(np.shape(problem.bias_regressors)[1])
    return int(problem.bias_control_points or 1)


def parameter_blocks(problem: MapProblem, spline: UniformCubicBSpline) -> dict:
    """{name: slice} of x: ``position`` (3K), ``quaternion`` (4K), ``range_bias`` (A·L), ``baro_offset`` (1)."""
    K, A = spline.n_control, problem.anchors.shape[0]
    L = bias_width(problem)
    return {"position": slice(0, 3 * K), "quaternion": slice(3 * K, 7 * K),
            "range_bias": slice(7 * K, 7 * K + A * L), "baro_offset": slice(7 * K + A * L, 7 * K + A * L + 1)}


def truth_parameters(problem: MapProblem, spline: UniformCubicBSpline, time, position, quaternion,
                     baro_offset: float, range_bias=None) -> np.ndarray:
    """x (n,) of the trajectory sampled at ``time`` (N,) s — ``position`` (N, 3) m, ``quaternion``
    (N, 4) (body → world, w first) — least-squares fitted by the spline, o_bar ``baro_offset`` m,
    and the range-bias parameters: ``range_bias`` (A·L,) m if given, else zeros."""
    q = np.array(quaternion, dtype=np.float64)
    q[1:] *= np.cumprod(np.where(np.sum(q[1:] * q[:-1], axis=1) < 0, -1.0, 1.0))[:, None]  # one sign
    cp = spline.fit(np.asarray(time, dtype=np.float64), np.asarray(position, dtype=np.float64))
    cq = spline.fit(np.asarray(time, dtype=np.float64), q)
    cq /= np.linalg.norm(cq, axis=1, keepdims=True)
    n_bias = problem.anchors.shape[0] * bias_width(problem)
    bias = np.zeros(n_bias) if range_bias is None else np.asarray(range_bias, dtype=np.float64).reshape(n_bias)
    return np.concatenate([cp.ravel(), cq.ravel(), bias, [float(baro_offset)]])


def fisher_information(problem: MapProblem, spline: UniformCubicBSpline, x) -> np.ndarray:
    """F = JᵀJ (n, n) of the whitened residuals at x (n,), in x's order, least-squares weights
    (any Huber loss of ``problem`` is left out: at the truth most ranges sit on its quadratic
    part). The problem's priors (attitude, range bias) count as the measurements they are; an
    attitude prior is centred on x's own quaternion control points."""
    from dataclasses import replace

    problem = replace(problem, robust_scale=0.0)
    asm = _assembler(problem, spline, x)
    compiled = CompiledProblem(asm)
    H, _, _ = compiled.normal_equations(np.asarray(x, dtype=np.float64))
    F = np.empty_like(H)
    order = compiled.order
    F[np.ix_(order, order)] = H
    return F


def _scaled_eigh(F, relative_tolerance: float):
    """Eigen-decomposition of D⁻¹ F D⁻¹, D = sqrt(diag F) (each parameter to unit information, so
    the eigenvalues compare directions, not units); eigenvalues below ``relative_tolerance`` ×
    the largest count as zero (undetermined)."""
    d = np.sqrt(np.clip(np.diag(F), 0.0, None))
    free = d <= 0.0
    d[free] = 1.0
    S = F / d[:, None] / d[None, :]
    S[free, :] = 0.0
    S[:, free] = 0.0
    w, V = np.linalg.eigh(0.5 * (S + S.T))
    zero = w <= relative_tolerance * max(float(w.max()), 1e-300)
    return w, V, d, zero


def covariance(F, relative_tolerance: float = 1e-12) -> np.ndarray:
    """F⁻¹ (n, n): the Cramér–Rao bound. A direction F does not determine (relative eigenvalue below
    ``relative_tolerance``) gets infinite variance wherever it enters (rows and columns of the
    parameters it moves are inf)."""
    w, V, d, zero = _scaled_eigh(F, relative_tolerance)
    Vd = V[:, ~zero]
    C = (Vd / w[~zero]) @ Vd.T / d[:, None] / d[None, :]
    if zero.any():
        moved = np.any(np.abs(V[:, zero]) > 1e-6, axis=1)
        C[moved, :] = np.inf
        C[:, moved] = np.inf
    return C


@dataclass
class Direction:
    """One direction v (n,) of parameter space and what it moves. ``information`` vᵀFv of the
    unit-scaled problem (relative to its largest: 1 = the best determined); ``std`` the predicted
    std of the parameters along v (m-like: of the scaled coordinate, × the parameters' own scale);
    ``translation`` (3,) m and ``yaw`` rad: the mean shift and the rotation about the vertical of
    the position control points per unit step; ``share`` {block: fraction of ‖v‖²}."""

    information: float
    vector: np.ndarray
    translation: np.ndarray
    yaw: float
    share: dict


def weakest_directions(F, problem: MapProblem, spline: UniformCubicBSpline, x, count: int = 3,
                       relative_tolerance: float = 1e-12) -> list:
    """The ``count`` least determined directions of F (n, n) at x (n,): ``Direction`` each, from the
    smallest relative eigenvalue up (0 where undetermined), the vector in x's units."""
    w, V, d, _ = _scaled_eigh(F, relative_tolerance)
    K = spline.n_control
    blocks = parameter_blocks(problem, spline)
    cp = np.asarray(x[: 3 * K]).reshape(K, 3)
    centre = cp.mean(axis=0)
    lever = np.column_stack([-(cp[:, 1] - centre[1]), cp[:, 0] - centre[0]])  # d(x, y)/dψ about the centre
    out = []
    for k in np.argsort(w)[:count]:
        v = V[:, k] / d
        v /= np.linalg.norm(v)
        dp = v[: 3 * K].reshape(K, 3)
        yaw = float(np.sum(dp[:, :2] * lever) / max(np.sum(lever * lever), 1e-300))
        share = {name: float(np.sum(v[s] ** 2)) for name, s in blocks.items()}
        out.append(Direction(information=float(max(w[k], 0.0) / w.max()), vector=v,
                             translation=dp.mean(axis=0), yaw=yaw, share=share))
    return out


def range_bias_std(C, problem: MapProblem, spline: UniformCubicBSpline, time, regressors=None) -> np.ndarray:
    """(A, T) m: the predicted std of each anchor's range bias at ``time`` (T,) s from the
    covariance C (n, n): b_a(t) (IBE's bias trajectory), the constant o_a (RIBE), or — for a
    problem with ``bias_regressors`` — h(t)ᵀθ_a with ``regressors`` (T, N_b) the rows at those times."""
    A, L = problem.anchors.shape[0], bias_width(problem)
    o = 7 * spline.n_control
    time = np.asarray(time, dtype=np.float64)
    out = np.empty((A, time.size))
    if problem.bias_regressors is not None:
        if regressors is None or np.shape(regressors) != (time.size, L):
            raise ValueError(f"a problem with bias regressors needs their rows at the {time.size} times: ({time.size}, {L})")
        for a in range(A):
            block = C[o + a * L: o + (a + 1) * L, o + a * L: o + (a + 1) * L]
            out[a] = _std(np.einsum("tj,jk,tk->t", regressors, np.nan_to_num(block, posinf=0.0), regressors),
                          np.all(np.isfinite(block)))
        return out
    if L == 1:
        out[:] = np.sqrt(np.diag(C)[o: o + A])[:, None]
        return out
    i, W = bias_trajectory_spline(spline, L).basis(time)
    for a in range(A):
        cols = o + a * L + i[:, None] + np.arange(4)                   # (T, 4)
        block = C[cols[:, :, None], cols[:, None, :]]                  # (T, 4, 4)
        finite = np.all(np.isfinite(block), axis=(1, 2))
        out[a] = _std(np.einsum("tj,tjk,tk->t", W, np.nan_to_num(block, posinf=0.0), W), finite)
    return out


def _std(variance, finite) -> np.ndarray:
    """sqrt of a variance (clipped at 0), inf where the covariance it came from is not finite
    (an undetermined direction; 0·inf would give nan)."""
    return np.where(finite, np.sqrt(np.maximum(variance, 0.0)), np.inf)


def range_error_gradient(problem: MapProblem, spline: UniformCubicBSpline, x, time, anchor):
    """(g (M, 12), cols (M, 12)): the range errors e_k = z_k − ‖p_a − p(t_k)‖ (2-2) at ``time``
    (M,) s for ``anchor`` (M,) int against the position control points: ∂e_k/∂x[cols[k]] = g[k]
    (the 4 control points of t_k's segment, 3 coordinates each), g = w_j u_k with u_k the unit
    vector from the vehicle to the anchor (δe = u_kᵀ δp(t_k))."""
    K = spline.n_control
    time = np.asarray(time, dtype=np.float64)
    anchor = np.asarray(anchor, dtype=np.int64)
    i, W = spline.basis(time)
    u = problem.anchors[anchor] - spline.evaluate(np.asarray(x[: 3 * K]).reshape(K, 3), time)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    g = (W[:, :, None] * u[:, None, :]).reshape(len(time), 12)
    cols = (3 * (i[:, None, None] + np.arange(4)[None, :, None]) + np.arange(3)[None, None, :]).reshape(len(time), 12)
    return g, cols


def range_error_std(C, problem: MapProblem, spline: UniformCubicBSpline, x, time, anchor) -> np.ndarray:
    """(M,) m: the predicted std of the range error e_k = z_k − ‖p_a − p̂(t_k)‖ (2-2) at ``time``
    (M,) s for ``anchor`` (M,) int, from the trajectory's uncertainty alone (the position block of
    C): δe = u_kᵀ δp(t_k), u_k the unit vector from the vehicle to the anchor."""
    g, cols = range_error_gradient(problem, spline, x, time, anchor)
    block = C[cols[:, :, None], cols[:, None, :]]                       # (M, 12, 12)
    finite = np.all(np.isfinite(block), axis=(1, 2))
    return _std(np.einsum("mi,mij,mj->m", g, np.nan_to_num(block, posinf=0.0), g), finite)
