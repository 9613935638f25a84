"""Non-causal continuous-time MAP estimator of one lap's trajectory (6-7)–(6-9).

The trajectory is a uniform cubic B-spline in time (``uwb_ibe.offboard.bspline``) for the position p(t)
(3 component splines) and for the attitude quaternion q(t) (4 component splines, body → world,
Hamilton, (w, x, y, z)), with knots ``knot_spacing`` ≈ 0.5 s apart (thesis 5-1-1/6-1-1). The
unknowns are the control points of both, one antenna offset o_a per anchor and one barometer
offset o_bar for the lap. The problem — data, measurement models (accelerometer (5-7), gyro
(5-8), barometer (5-6), reliable ranges (6-8)), priors and whitened residuals — is
``uwb_ibe.offboard.map_problem``; this module solves it.

The IMU is averaged over windows of the estimator period (the thesis assumes it unbiased).

Solver: Levenberg–Marquardt. Every residual touches the 4 consecutive control points of its
spline segment (plus an offset). The Jacobians come from ``uwb_ibe.offboard.map_jacobians`` — written out
by hand, compiled, accumulated straight into JᵀJ and Jᵀr — or, with ``jacobian="autodiff"``,
from the PyTorch functions of ``uwb_ibe.offboard.map_problem`` with ``torch.func.vmap(torch.func.jacfwd(...))``
(forward mode, vectorised over residuals), assembled into a dense J: the reference the analytic
ones are tested against (torch is imported only there, on first use). With the control
points interleaved (``map_jacobians.solver_order``), JᵀJ is banded plus a dense arrow (offsets,
o_bar), and the damped normal equations (JᵀJ + μ diag JᵀJ) δ = −Jᵀr are solved by a
banded-plus-arrow Cholesky. Convergence:
an accepted step that lowers the cost by less than ``tolerance`` (relative, 1e-3 by default: on
a 15 s lap the positions then move by well under a millimetre), or a step whose largest
position change is below 1e-6 m, or no descending step left. A solve that hits
``max_iterations`` first reports ``converged = False``.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from uwb_ibe.offboard.bspline import UniformCubicBSpline
from uwb_ibe.offboard.map_jacobians import CompiledProblem, solve_arrow, solver_order
from uwb_ibe.offboard.map_problem import MapProblem, _Assembler

__all__ = ["MapResult", "solve_map", "average_imu"]

# Levenberg–Marquardt (solve_map): the damping μ scales diag(JᵀJ) (Marquardt's scaling)
LM_INITIAL_DAMPING = 1e-2      # μ at the first iteration
LM_DAMPING_UP = 4.0            # μ ×= this after a step that does not lower the cost
LM_DAMPING_DOWN = 3.0          # μ /= this after an accepted step
LM_MIN_DAMPING = 1e-9          # μ never falls below this
LM_MAX_TRIES = 10              # rejected steps per iteration before the point is taken as a minimum


def shift_rows(n_control: int, n: int) -> np.ndarray:
    """(3, n) rows that take x = [c_p (3K), ...] to the mean of each position coordinate's control
    points: the common shift of the trajectory (K = ``n_control``)."""
    rows = np.zeros((3, n))
    for c in range(3):
        rows[c, c: 3 * n_control: 3] = 1.0 / n_control
    return rows


def average_imu(imu_time, accel, gyro, period: float):
    """IMU samples averaged over consecutive windows of ``period`` s: (time (N,), accel (N, 3),
    gyro (N, 3), samples per window (N,)). Windows with no sample are dropped."""
    t0 = imu_time[0]
    k = np.floor((imu_time - t0) / period + 1e-9).astype(np.int64)
    n = k[-1] + 1
    count = np.bincount(k, minlength=n)
    keep = count > 0
    mean = lambda x: np.stack([np.bincount(k, weights=x[:, d], minlength=n) for d in range(3)], axis=1)[keep] / count[keep][:, None]
    t = np.bincount(k, weights=imu_time, minlength=n)[keep] / count[keep]
    return t, mean(accel), mean(gyro), count[keep]


@dataclass
class MapResult:
    """position_control (K, 3), quaternion_control (K, 4), antenna_offset (A,) m (RIBE) or
    bias_control (A, N_c) m (IBE), baro_offset m,
    the spline, converged, iterations, cost history (½‖r‖²), residual rms per measurement type,
    and the wall time s.

    Conditioning (the Gauss–Newton covariance (JᵀJ)⁻¹ of the last linearisation, whitened
    residuals, so in m): ``translation_std`` (3,) m — the std of a common shift of the whole
    trajectory (the mean of the position control points), the direction that free antenna
    offsets and the barometer offset make weakly observable; ``offset_std`` (A,) m — of the
    antenna offsets (RIBE; None for IBE); ``baro_offset_std`` m.
    """

    spline: UniformCubicBSpline
    position_control: np.ndarray
    quaternion_control: np.ndarray
    antenna_offset: np.ndarray
    baro_offset: float
    bias_control: np.ndarray | None
    converged: bool
    iterations: int
    cost: list = field(default_factory=list)
    rms: dict = field(default_factory=dict)
    seconds: float = 0.0
    translation_std: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    offset_std: np.ndarray | None = None
    baro_offset_std: float = float("nan")

    def position(self, t) -> np.ndarray:
        return self.spline.evaluate(self.position_control, t)

    def velocity(self, t) -> np.ndarray:
        return self.spline.evaluate(self.position_control, t, order=1)

    def quaternion(self, t) -> np.ndarray:
        q = self.spline.evaluate(self.quaternion_control, t)
        return q / np.linalg.norm(q, axis=1, keepdims=True)


def lap_spline(problem: MapProblem, initial_time, knot_spacing: float = 0.5) -> UniformCubicBSpline:
    """The position/quaternion spline of ``problem``'s lap MAP started from estimates at
    ``initial_time``: its interval spans every measurement and estimate time."""
    t_all = np.concatenate([problem.imu_time, problem.range_time, problem.baro_time, np.asarray(initial_time)])
    return UniformCubicBSpline(float(t_all.min()), float(t_all.max()), knot_spacing)


def solve_map(problem: MapProblem, initial_position, initial_quaternion, initial_time, *,
              baro_offset: float = 0.0, initial_bias=None, knot_spacing: float = 0.5, max_iterations: int = 10,
              tolerance: float = 1e-3, position_tolerance: float = 1e-6, trace: list | None = None,
              jacobian: str = "analytic", conditioning: bool = True) -> MapResult:
    """MAP trajectory of one lap (6-9) by Levenberg–Marquardt from the onboard estimates.

    initial_time (Ne,), initial_position (Ne, 3), initial_quaternion (Ne, 4): the onboard
    estimates, fitted by the splines to start from; baro_offset: the previous lap's o_bar;
    initial_bias: the range-bias parameters to start from ((A·L,) m; the prior mean if the
    problem has one, else zeros). jacobian: ``"analytic"`` — the compiled hand-written Jacobians
    of ``uwb_ibe.offboard.map_jacobians``, accumulated straight into JᵀJ (milliseconds per iteration);
    ``"autodiff"`` — PyTorch's forward-mode Jacobians of this module's residual functions (the
    reference; the two agree to rounding, tests/test_map_jacobians.py). conditioning: compute the
    conditioning fields (False for a stage whose result is only a start: they stay NaN).
    """
    if jacobian not in ("analytic", "autodiff"):
        raise ValueError(f"jacobian must be 'analytic' or 'autodiff', got {jacobian!r}")
    wall0 = time.perf_counter()
    spline = lap_spline(problem, initial_time, knot_spacing)
    q0 = np.array(initial_quaternion, dtype=np.float64)
    # consistent quaternion signs along the lap (q and −q are the same attitude)
    flips = np.cumprod(np.where(np.sum(q0[1:] * q0[:-1], axis=1) < 0, -1.0, 1.0))
    q0[1:] *= flips[:, None]
    cp = spline.fit(initial_time, initial_position)
    cq = spline.fit(initial_time, q0)
    cq /= np.linalg.norm(cq, axis=1, keepdims=True)
    asm = _Assembler(spline, problem)
    asm.cq0 = cq.copy()
    bias0 = asm.offset_prior_mean if initial_bias is None else np.asarray(initial_bias, dtype=np.float64).reshape(-1)
    x = np.concatenate([cp.ravel(), cq.ravel(), bias0, [baro_offset]])
    # the normal equations in the solver's order (control points interleaved: banded plus an arrow)
    order = solver_order(asm.K, asm.n)
    if jacobian == "analytic":
        compiled = CompiledProblem(asm)
        cost_at, normal_equations = compiled.cost, lambda x: compiled.normal_equations(x)[:2]
    else:
        cost_at = asm.cost

        def normal_equations(x):
            r, J = asm.linearize(x)
            J = J[:, order]
            return J.T @ J, J.T @ r
    cost = cost_at(x)
    history = [cost]
    mu = LM_INITIAL_DAMPING
    converged = False
    it = 0
    H = None
    for it in range(1, max_iterations + 1):
        H, g = normal_equations(x)
        d = np.diag(H).copy()
        d[d <= 0] = 1.0
        accepted = False
        for _ in range(LM_MAX_TRIES):
            step = np.empty_like(x)
            step[order] = -solve_arrow(H, g, asm.K, add_diagonal=mu * d)
            x_new = x + step
            cost_new = cost_at(x_new)
            if np.isfinite(cost_new) and cost_new < cost:
                accepted = True
                break
            mu *= LM_DAMPING_UP
        if not accepted:
            converged = True  # no descent direction left: at a minimum (to machine precision)
            break
        decrease = (cost - cost_new) / max(cost, 1e-300)
        if trace is not None:
            trace.append({"cost": cost_new, "decrease": decrease, "mu": mu,
                          "max_position_step": float(np.max(np.abs(step[: 3 * asm.K]))),
                          "max_quaternion_step": float(np.max(np.abs(step[3 * asm.K: 7 * asm.K])))})
        x, cost = x_new, cost_new
        history.append(cost)
        mu = max(mu / LM_DAMPING_DOWN, LM_MIN_DAMPING)
        if decrease < tolerance or np.max(np.abs(step[: 3 * asm.K])) < position_tolerance:
            converged = True
            break
    if jacobian == "analytic":
        r_imu, r_rng, r_bar = compiled.residuals(x)
    else:
        r_imu, r_rng, r_bar, _ = (t.numpy() for t in asm.residuals(x))
    rms = {"accel": float(np.sqrt(np.mean(r_imu[:, :3] ** 2))) if r_imu.size else 0.0,
           "gyro": float(np.sqrt(np.mean(r_imu[:, 3:] ** 2))) if r_imu.size else 0.0,
           "range": float(np.sqrt(np.mean(r_rng ** 2))) if r_rng.size else 0.0,
           "baro": float(np.sqrt(np.mean(r_bar ** 2))) if r_bar.size else 0.0}
    K, A = asm.K, asm.A
    conditioning = _conditioning(H, asm, order) if H is not None and conditioning else {}
    return MapResult(spline=spline, position_control=x[: 3 * K].reshape(K, 3),
                     quaternion_control=x[3 * K: 7 * K].reshape(K, 4),
                     antenna_offset=x[7 * K: 7 * K + A].copy() if asm.L == 1 else np.zeros(A),
                     bias_control=x[7 * K: 7 * K + A * asm.L].reshape(A, asm.L).copy() if asm.L > 1 else None,
                     baro_offset=float(x[-1]),
                     converged=converged, iterations=it, cost=history, rms=rms,
                     seconds=time.perf_counter() - wall0, **conditioning)


def _conditioning(H, asm, order) -> dict:
    """MapResult's conditioning fields from the information matrix H = JᵀJ (n, n) in the
    solver's ``order`` (``map_jacobians.solver_order``; see MapResult)."""
    K, A = asm.K, asm.A
    # the directions: the mean of each position coordinate's control points, the offsets, o_bar
    rows = np.zeros((3 + A + 1, asm.n))
    rows[:3] = shift_rows(K, asm.n)
    if asm.L == 1:
        rows[3 + np.arange(A), asm.o_uwb + np.arange(A)] = 1.0
    rows[-1, asm.o_bar] = 1.0
    rows = rows[:, order]
    # a parameter no residual touches (an anchor without a reliable range this lap and no prior)
    # is left out: it does not move the others, its own std is infinite
    free = np.diag(H) <= 0.0
    H = H.copy()
    H[free, free] = 1.0
    try:
        cov_rows = solve_arrow(H, rows.T, asm.K)  # H⁻¹ Rᵀ
        var = np.einsum("ij,ji->i", rows, cov_rows)
        var[np.abs(rows[:, free]).sum(1) > 0] = np.inf
    except np.linalg.LinAlgError:
        var = np.full(rows.shape[0], np.inf)
    std = np.sqrt(np.maximum(var, 0.0))
    return {"translation_std": std[:3], "offset_std": std[3: 3 + A] if asm.L == 1 else None,
            "baro_offset_std": float(std[-1])}


def warm_up() -> None:
    """Solve a tiny MAP (2 s hovering, 4 anchors) with antenna offsets and with bias trajectories:
    the first call of each compiled kernel in a process loads it (numba's cache), which a
    server's worker pays at start instead of at a vehicle's first lap."""
    t = np.arange(0.0, 2.0, 0.02)
    anchors = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 2.0], [4.0, 4.0, 0.0], [0.0, 4.0, 2.0]])
    p = np.array([2.0, 2.0, 1.0])
    ra = np.arange(t.size) % 4
    problem = MapProblem(imu_time=t, accel=np.tile([0.0, 0.0, 9.81], (t.size, 1)), gyro=np.zeros((t.size, 3)),
                         imu_count=np.ones(t.size), range_time=t, range_anchor=ra,
                         range=np.linalg.norm(anchors[ra] - p, axis=1), baro_time=t[::5],
                         baro_altitude=np.full(t[::5].size, 1.0), anchors=anchors)
    start = (np.tile(p, (t.size, 1)), np.tile([1.0, 0.0, 0.0, 0.0], (t.size, 1)), t)
    solve_map(problem, *start, max_iterations=1)
    solve_map(dataclasses.replace(problem, bias_control_points=4, robust_scale=2.0), *start, max_iterations=1)
