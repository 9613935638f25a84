"""One lap's MAP problem (6-7)–(6-9): its data, priors, range loss and whitened residuals.

The unknowns x = [c_p (K·3), c_q (K·4), range bias (A·L), o_bar (1)]: the control points of the
position spline p(t) m and of the attitude quaternion spline q(t) (body → world, Hamilton,
(w, x, y, z)), both ``uwb_ibe.offboard.bspline.UniformCubicBSpline`` with K control points; the range-bias
parameters of each of the A anchors (L = 1: one antenna offset o_a; L = N_c: the control points
of a bias trajectory b_a(t); L = N_b: regressor coefficients θ_a); the barometer offset o_bar m.
The measurement models, each residual divided by its noise standard deviation:

* accelerometer (5-7): f = R(q)ᵀ (p̈ − g), g = (0, 0, −9.81) m/s² (our R maps body to world, so
  the thesis's "rotation from the inertial to the body frame" is Rᵀ);
* gyro (5-8): ω = 2 vec(q* ⊗ q̇) / ‖q‖² (the body rate of the normalised q; the thesis's form with
  + q̃ × q̃̇ is the same quantity in its quaternion convention);
* barometer (5-6): z = p_z + o_bar;
* reliable ranges (6-8): z = ‖p_a − p‖ + o_a (IBE adds bias trajectories, chapter 5);
* and a weak prior ‖c_q‖² = 1 on every quaternion control point, because the scale of four free
  quaternion component splines is not observable.

``MapProblem`` holds the data and noise levels; ``arrow_prior_rows`` the quadratic priors on the
dense parameters (range bias, o_bar); ``huber_cost``/``huber_weight`` the optional robust loss of
the ranges. The residual functions are written in PyTorch, and ``_Assembler`` (the parameter
layout and index tables, which ``uwb_ibe.offboard.map_jacobians`` compiles from) evaluates them and
their forward-mode Jacobians (``torch.func.vmap(torch.func.jacfwd(...))``): the autodiff
reference of the analytic Jacobians. Torch is imported only there, on first use.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from uwb_ibe.offboard.bspline import bias_trajectory_spline
from uwb_ibe.protocol.rotation import GRAVITY, quaternion_matrix_rows

__all__ = ["MapProblem", "arrow_prior_rows", "anchor_directions", "huber_cost", "huber_weight"]


# ---------------------------------------------------------------------- residual functions (torch)
def _quat_rotate_transpose(q, v):
    """Rᵀ(q) v for a unit quaternion q (4,) (body → world), v (3,)."""
    import torch

    R = torch.stack([torch.stack(row) for row in quaternion_matrix_rows(q[0], q[1], q[2], q[3])])
    return R.T @ v


def _imu_residual(cp, cq, w0, w1, w2, acc, gyr, inv_acc, inv_gyr):
    """(5-7), (5-8) for one averaged IMU sample: cp (4, 3), cq (4, 4) local control points."""
    import torch

    g = torch.tensor(GRAVITY, dtype=cp.dtype)
    p_dd = w2 @ cp
    q = w0 @ cq
    q_d = w1 @ cq
    n2 = q @ q
    f = _quat_rotate_transpose(q / torch.sqrt(n2), p_dd - g)
    qw, qv = q[0], q[1:]
    qw_d, qv_d = q_d[0], q_d[1:]
    omega = 2.0 * (qw * qv_d - qw_d * qv - torch.linalg.cross(qv, qv_d)) / n2
    return torch.cat([(acc - f) * inv_acc, (gyr - omega) * inv_gyr])


def _range_residual(cp, bias, w0, wb, anchor, z, inv_std, reference, tdoa):
    """(6-8) / (5-5): cp (4, 3) local control points; bias (L,) the range-bias parameters this
    range touches with weights wb (L,): RIBE's antenna offset o_a (L = 1, wb = 1) or IBE's 4
    local control points of the anchor's bias trajectory b_a(t). A TDOA range difference (tdoa
    1, else 0): less the distance to its ``reference`` anchor (3,) m, and the offsets o_B − o_A
    (wb = (1, −1))."""
    import torch

    d = anchor - w0 @ cp
    e = reference - w0 @ cp
    return ((z - (torch.sqrt(d @ d) - tdoa * torch.sqrt(e @ e)) - wb @ bias) * inv_std).reshape(1)


def _baro_residual(cpz, offset, w0, z, inv_std):
    """(5-6): cpz (4,) local z control points, offset o_bar."""
    return ((z - w0 @ cpz - offset) * inv_std).reshape(1)


def _norm_residual(c, c0, weight, prior):
    """‖c‖² = 1 (weight) and, if prior > 0, c ≈ c0 (the start) with std 1/prior, per control point."""
    import torch

    return torch.cat([((c @ c - 1.0) * weight).reshape(1), (c - c0) * prior])


def _with_value(f):
    """f → g returning (f, f): jacfwd(g, has_aux=True) yields the Jacobian and the value at once."""
    def g(*args):
        r = f(*args)
        return r, r
    return g


@functools.cache
def _batched() -> SimpleNamespace:
    """The residual functions vectorised over residuals (``F_IMU``, ``F_RANGE``, ``F_BARO``,
    ``F_NORM``) and their forward-mode Jacobians with the values (``J_IMU`` … ``J_NORM``), made
    (and torch imported) on the first call."""
    from torch.func import jacfwd, vmap

    return SimpleNamespace(
        J_IMU=vmap(jacfwd(_with_value(_imu_residual), argnums=(0, 1), has_aux=True),
                   in_dims=(0, 0, 0, 0, 0, 0, 0, None, None)),
        F_IMU=vmap(_imu_residual, in_dims=(0, 0, 0, 0, 0, 0, 0, None, None)),
        J_RANGE=vmap(jacfwd(_with_value(_range_residual), argnums=(0, 1), has_aux=True),
                     in_dims=(0, 0, 0, 0, 0, 0, None, 0, 0)),
        F_RANGE=vmap(_range_residual, in_dims=(0, 0, 0, 0, 0, 0, None, 0, 0)),
        J_BARO=vmap(jacfwd(_with_value(_baro_residual), argnums=(0, 1), has_aux=True), in_dims=(0, None, 0, 0, None)),
        F_BARO=vmap(_baro_residual, in_dims=(0, None, 0, 0, None)),
        J_NORM=vmap(jacfwd(_with_value(_norm_residual), has_aux=True), in_dims=(0, 0, None, None)),
        F_NORM=vmap(_norm_residual, in_dims=(0, 0, None, None)))


# ---------------------------------------------------------------------- the problem
@dataclass
class MapProblem:
    """One lap's data for the MAP estimator. Times s, positions m, see module doc.

    imu_time (Ni,), accel (Ni, 3), gyro (Ni, 3): averaged IMU; imu_count (Ni,) raw samples per
    average (the noise of an average is σ/√count). range_time/anchor/range (Nr,): the ranges used
    (RIBE: the reliable ones). baro_time/altitude (Nz,). anchors (A, 3).
    bias_control_points: 0 — one constant antenna offset o_a per anchor (RIBE, (6-8)); N_c ≥ 4 —
    a bias trajectory b_a(t) per anchor, a uniform cubic B-spline in time with N_c control points
    over the lap (IBE, (5-5)). range_bias_prior_std (m): optional prior on those parameters,
    centred on ``range_bias_prior_mean`` ((A·L,) m; zeros if None) — RIBE holds its antenna
    offsets near the previous lap's this way (an addition: the thesis frees them every lap).
    bias_regressors (Nr, N_b): instead, the range bias of range k is h_kᵀθ_a, one parameter vector
    θ_a (N_b,) per anchor and given regressor rows h_k (e.g. the SBE's Fourier profile of the path
    variable, (2-12), at each range's η): the batch form of chapter 4's augmented state over a lap
    (``uwb_ibe.offboard.observability`` uses it; bias_control_points must be 0).
    robust_scale k (dimensionless, in units of the range's σ; 0: least squares as in (6-9)): the
    Huber loss ρ(r) = ½r² for |r| ≤ k, k|r| − ½k² beyond, on the whitened range residuals r
    (an addition: NLOS ranges the classifier let through pull the trajectory linearly, not
    quadratically).
    range_reference (Nr,): TDOA range differences (``uwb_ibe.protocol.ranging``): the anchor A of
    each row (−1: a two-way range); a difference's residual is z − (‖p_B − p‖ − ‖p_A − p‖) − o_B + o_A
    (RIBE's offsets; with bias trajectories or regressors only two-way ranges).
    """

    imu_time: np.ndarray
    accel: np.ndarray
    gyro: np.ndarray
    imu_count: np.ndarray
    range_time: np.ndarray
    range_anchor: np.ndarray
    range: np.ndarray
    baro_time: np.ndarray
    baro_altitude: np.ndarray
    anchors: np.ndarray
    accel_std: float = 3.4
    gyro_std: float = 0.14
    uwb_std: float = 0.05
    baro_std: float = 0.44
    quaternion_norm_weight: float = 10.0
    attitude_prior_std: float = 0.0
    range_bias_prior_std: float = 0.0
    bias_control_points: int = 0
    range_bias_prior_mean: np.ndarray | None = None
    robust_scale: float = 0.0
    bias_regressors: np.ndarray | None = None
    offset_deviation_std: float = 0.0
    baro_offset_prior_std: float = 0.0
    baro_offset_prior_mean: float = 0.0
    offset_shift_directions: np.ndarray | None = None
    offset_shift_std: float = 0.0
    range_reference: np.ndarray | None = None


def anchor_directions(anchors, point) -> np.ndarray:
    """The unit vectors u_a (A, 3) from each anchor (A, 3) m to ``point`` (3,) m: ∂‖p − p_a‖/∂p at
    p = point, how a shift δ of a lap near it changes each anchor's range (u_a·δ)."""
    d = np.asarray(point, dtype=np.float64) - np.asarray(anchors, dtype=np.float64)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def arrow_prior_rows(problem: MapProblem, n_bias: int):
    """The square-root rows S ((R, n_bias + 1)) and mean m ((n_bias + 1,)) of the MAP's quadratic
    priors on its dense parameters x_s = [range bias (n_bias), o_bar]: cost ½‖S(x_s − m)‖².

    * offset_deviation_std σ_d (RIBE's antenna offsets, n_bias = A): ½‖(I − 11ᵀ/A) o‖²/σ_d² — the
      offsets as the hardware has them, a common antenna delay (free) plus per-anchor deviations
      of scale σ_d. It makes a common shift δ of the lap observable where free offsets would take
      it (o_a + u_a·δ): the shift moves each anchor's offset by its own u_a·δ, not by a common one.
    * offset_shift_std σ_s (m, with offset_deviation_std and ``offset_shift_directions`` U (A, 3),
      ``anchor_directions`` of the lap): ½‖Bᵀo‖²/σ_s², B an orthonormal basis of the columns of
      (I − 11ᵀ/A)U — the deviations a shift δ of the lap would put into the offsets (u_a·δ, less
      their mean). A small loop's ranges hardly tell that part of the deviations from a shift
      (its directions hardly change over the lap), and what tells them apart there, effects of
      second order, is what real line-of-sight ranges get wrong; held to σ_s, the shift is fixed
      by the hardware's model instead: offsets of one kind of anchor have no preferred direction.
    * baro_offset_prior_std σ (m): ½(o_bar − baro_offset_prior_mean)²/σ² — a height sensor whose
      offset is known (an absolute one, e.g. a time-of-flight height above the floor: mean 0).
    Zero rows when both are 0 (off)."""
    rows, n = [], n_bias + 1
    if problem.offset_deviation_std > 0:
        if problem.bias_control_points or problem.bias_regressors is not None:
            raise ValueError("offset_deviation_std needs one antenna offset per anchor (bias_control_points 0)")
        S = np.zeros((n_bias, n))
        centring = np.eye(n_bias) - 1.0 / n_bias
        S[:, :n_bias] = centring / problem.offset_deviation_std
        rows.append(S)
        if problem.offset_shift_std > 0:
            if problem.offset_shift_directions is None:
                raise ValueError("offset_shift_std needs offset_shift_directions (anchor_directions of the lap)")
            basis, _, _ = np.linalg.svd(centring @ np.asarray(problem.offset_shift_directions, dtype=np.float64),
                                        full_matrices=False)
            S = np.zeros((basis.shape[1], n))
            S[:, :n_bias] = basis.T / problem.offset_shift_std
            rows.append(S)
    if problem.baro_offset_prior_std > 0:
        S = np.zeros((1, n))
        S[0, -1] = 1.0 / problem.baro_offset_prior_std
        rows.append(S)
    mean = np.zeros(n)
    mean[-1] = problem.baro_offset_prior_mean
    return (np.vstack(rows) if rows else np.zeros((0, n))), mean


def huber_cost(r, k: float) -> np.ndarray:
    """Huber loss of whitened residuals r (any shape): ½r² for |r| ≤ k, k|r| − ½k² beyond; k ≤ 0
    is plain least squares ½r²."""
    r = np.asarray(r, dtype=np.float64)
    if k <= 0:
        return 0.5 * r * r
    a = np.abs(r)
    return np.where(a <= k, 0.5 * r * r, k * a - 0.5 * k * k)


def huber_weight(r, k: float) -> np.ndarray:
    """IRLS weight ρ'(r)/r of the Huber loss: 1 for |r| ≤ k, k/|r| beyond (ones for k ≤ 0)."""
    r = np.asarray(r, dtype=np.float64)
    if k <= 0:
        return np.ones_like(r)
    return np.minimum(1.0, k / np.maximum(np.abs(r), 1e-300))


class _Assembler:
    """Index bookkeeping: x = [c_p (K·3), c_q (K·4), range bias (A·L), o_bar (1)], L = 1 (antenna
    offsets) or N_c (bias trajectories)."""

    def __init__(self, spline, problem: MapProblem):
        self.K = spline.n_control
        self.A = problem.anchors.shape[0]
        self.L = problem.bias_control_points if problem.bias_control_points else 1
        if problem.bias_control_points and problem.bias_control_points < 4:
            raise ValueError("bias_control_points must be 0 (offsets) or at least 4 (a cubic B-spline)")
        regressors = problem.bias_regressors
        if regressors is not None:
            regressors = np.asarray(regressors, dtype=np.float64)
            if problem.bias_control_points or regressors.ndim != 2 or regressors.shape[0] != len(problem.range_time):
                raise ValueError(f"bias_regressors must have shape (Nr, N_b) = ({len(problem.range_time)}, N_b) and "
                                 f"bias_control_points 0, got {regressors.shape} and {problem.bias_control_points}")
            self.L = regressors.shape[1]
        self.n = 7 * self.K + self.A * self.L + 1
        self.o_uwb = 7 * self.K
        self.o_bar = 7 * self.K + self.A * self.L
        P = problem
        f64 = lambda a: np.ascontiguousarray(a, dtype=np.float64)
        # IMU
        i, w0 = spline.basis(P.imu_time, 0)
        _, w1 = spline.basis(P.imu_time, 1)
        _, w2 = spline.basis(P.imu_time, 2)
        self.imu_i = i
        self.imu = (w0, w1, w2, f64(P.accel), f64(P.gyro))
        sq = np.sqrt(P.imu_count)[:, None]
        self.imu_scale = np.hstack([np.repeat(sq, 3, 1) / P.accel_std, np.repeat(sq, 3, 1) / P.gyro_std])
        # ranges
        i, w0 = spline.basis(P.range_time, 0)
        self.rng_i = i
        self.rng_anchor = np.asarray(P.range_anchor, dtype=np.int64)
        reference = (np.full(self.rng_anchor.shape, -1, np.int64) if P.range_reference is None
                     else np.asarray(P.range_reference, dtype=np.int64))
        tdoa = reference >= 0
        if tdoa.any() and (regressors is not None or self.L != 1):
            raise ValueError("TDOA range differences take one antenna offset per anchor (no bias trajectories "
                             "or regressors)")
        if tdoa.any() and not tdoa.all():
            raise ValueError("a lap's MAP takes two-way ranges or TDOA range differences, not both")
        if tdoa.any():   # o_B − o_A
            wb = np.stack([np.ones(len(i)), np.where(tdoa, -1.0, 0.0)], axis=1)
            self.rng_bias_idx = np.stack([self.rng_anchor, np.where(tdoa, reference, self.rng_anchor)], axis=1)
        elif regressors is not None:
            wb = regressors
            self.rng_bias_idx = self.rng_anchor[:, None] * self.L + np.arange(self.L)
        elif self.L == 1:
            wb = np.ones((len(i), 1))
            self.rng_bias_idx = self.rng_anchor[:, None]
        else:
            self.bias_spline = bias_trajectory_spline(spline, self.L)
            ib, wb = self.bias_spline.basis(P.range_time, 0)
            self.rng_bias_idx = self.rng_anchor[:, None] * self.L + ib[:, None] + np.arange(4)
        self.rng = (w0, f64(wb), f64(P.anchors[self.rng_anchor]), f64(P.range),
                    f64(P.anchors[np.where(tdoa, reference, self.rng_anchor)]), f64(tdoa))
        self.inv_uwb = 1.0 / P.uwb_std
        # barometer
        i, w0 = spline.basis(P.baro_time, 0)
        self.bar_i = i
        self.bar = (w0, f64(P.baro_altitude))
        self.inv_bar = 1.0 / P.baro_std
        self.norm_w = float(P.quaternion_norm_weight)
        self.prior_w = 1.0 / P.attitude_prior_std if P.attitude_prior_std > 0 else 0.0
        self.cq0 = None  # set by solve_map: the starting quaternion control points
        self.offset_prior_w = 1.0 / P.range_bias_prior_std if P.range_bias_prior_std > 0 else 0.0
        self.offset_prior_mean = (np.zeros(self.A * self.L) if P.range_bias_prior_mean is None
                                  else np.asarray(P.range_bias_prior_mean, dtype=np.float64).reshape(self.A * self.L))
        self.robust_scale = float(P.robust_scale)
        self.arrow_rows, self.arrow_mean = arrow_prior_rows(P, self.A * self.L)
        # column index tables
        j4 = np.arange(4)
        self.imu_cols = np.concatenate([
            (3 * (self.imu_i[:, None] + j4)[:, :, None] + np.arange(3)).reshape(-1, 12),
            (3 * self.K + 4 * (self.imu_i[:, None] + j4)[:, :, None] + np.arange(4)).reshape(-1, 16)], axis=1)
        self.rng_cols = np.concatenate([
            (3 * (self.rng_i[:, None] + j4)[:, :, None] + np.arange(3)).reshape(-1, 12),
            self.o_uwb + self.rng_bias_idx], axis=1)
        self.bar_cols = np.concatenate([3 * (self.bar_i[:, None] + j4) + 2,
                                        np.full((len(self.bar_i), 1), self.o_bar)], axis=1)
        self.norm_cols = 3 * self.K + 4 * np.arange(self.K)[:, None] + np.arange(4)

    def _tensors(self):
        """The data as torch tensors (imu, imu_scale, rng, bar), made on the first autodiff call."""
        import torch

        if not hasattr(self, "_torch_data"):
            tt = lambda a: torch.as_tensor(a)
            self._torch_data = (tuple(tt(a) for a in self.imu), tt(self.imu_scale), tuple(tt(a) for a in self.rng),
                                tuple(tt(a) for a in self.bar))
        return self._torch_data

    def _split(self, x):
        import torch

        x = torch.as_tensor(x)
        cp = x[: 3 * self.K].reshape(self.K, 3)
        cq = x[3 * self.K: 7 * self.K].reshape(self.K, 4)
        return cp, cq, x[self.o_uwb: self.o_bar], x[self.o_bar]

    def _local(self, x):
        import torch

        cp, cq, o_uwb, o_bar = self._split(x)
        if not hasattr(self, "_idx"):
            j4 = torch.arange(4)
            self._idx = (torch.as_tensor(self.imu_i)[:, None] + j4, torch.as_tensor(self.rng_i)[:, None] + j4,
                         torch.as_tensor(self.bar_i)[:, None] + j4, torch.as_tensor(self.rng_bias_idx))
        imu_idx, rng_idx, bar_idx, bias_idx = self._idx
        return (cp[imu_idx], cq[imu_idx], cp[rng_idx], o_uwb[bias_idx], cp[:, 2][bar_idx], o_bar, cq)

    def residuals(self, x):
        """Whitened residual blocks (imu (Ni, 6), range (Nr,), baro (Nz,), norm (K,))."""
        import torch

        f = _batched()
        cpi, cqi, cpr, o_r, cpb, o_b, cq = self._local(x)
        imu, imu_scale, rng, bar = self._tensors()
        w0, w1, w2, acc, gyr = imu
        r_imu = f.F_IMU(cpi, cqi, w0, w1, w2, acc, gyr, 1.0, 1.0) * imu_scale
        r_rng = f.F_RANGE(cpr, o_r, rng[0], rng[1], rng[2], rng[3], self.inv_uwb, rng[4], rng[5])[:, 0]
        r_bar = f.F_BARO(cpb, o_b, bar[0], bar[1], self.inv_bar)[:, 0]
        r_norm = f.F_NORM(cq, torch.as_tensor(self.cq0), self.norm_w, self.prior_w).reshape(-1)
        r_off = (torch.as_tensor(x)[self.o_uwb: self.o_bar] - torch.as_tensor(self.offset_prior_mean)) * self.offset_prior_w
        r_arrow = torch.as_tensor(self.arrow_rows) @ (torch.as_tensor(x)[self.o_uwb:] - torch.as_tensor(self.arrow_mean))
        r_norm = torch.cat([r_norm, r_off, r_arrow])
        return r_imu, r_rng, r_bar, r_norm

    def cost(self, x) -> float:
        """The MAP's negative log posterior: ½‖r‖² over every residual, the ranges' through
        ``huber_cost`` when ``robust_scale`` > 0."""
        r_imu, r_rng, r_bar, r_norm = self.residuals(x)
        quadratic = sum(float((r * r).sum()) for r in (r_imu, r_bar, r_norm))
        return 0.5 * quadratic + float(np.sum(huber_cost(r_rng.numpy(), self.robust_scale)))

    def linearize(self, x):
        """r (m,) and the dense Jacobian J (m, n) assembled from the local Jacobians."""
        import torch

        f = _batched()
        cpi, cqi, cpr, o_r, cpb, o_b, cq = self._local(x)
        imu, imu_scale, rng, bar = self._tensors()
        w0, w1, w2, acc, gyr = imu
        (J_imu_p, J_imu_q), r_imu = f.J_IMU(cpi, cqi, w0, w1, w2, acc, gyr, 1.0, 1.0)
        r_imu = r_imu * imu_scale
        J_imu = torch.cat([J_imu_p.reshape(-1, 6, 12), J_imu_q.reshape(-1, 6, 16)], dim=2) * imu_scale[:, :, None]
        (J_rp, J_ro), r_rng = f.J_RANGE(cpr, o_r, rng[0], rng[1], rng[2], rng[3], self.inv_uwb, rng[4], rng[5])
        r_rng = r_rng[:, 0]
        J_rng = torch.cat([J_rp.reshape(-1, 12), J_ro.reshape(-1, self.rng[1].shape[1])], dim=1)
        (J_bp, J_bo), r_bar = f.J_BARO(cpb, o_b, bar[0], bar[1], self.inv_bar)
        r_bar = r_bar[:, 0]
        J_bar = torch.cat([J_bp.reshape(-1, 4), J_bo.reshape(-1, 1)], dim=1)
        J_norm, r_norm = f.J_NORM(cq, torch.as_tensor(self.cq0), self.norm_w, self.prior_w)  # (K, 5, 4), (K, 5)
        J_norm = J_norm.reshape(-1, 4)
        r_norm = r_norm.reshape(-1)
        n_imu, n_rng, n_bar = r_imu.numel(), r_rng.numel(), r_bar.numel()
        n_arrow = self.arrow_rows.shape[0]
        m = n_imu + n_rng + n_bar + 5 * self.K + self.A * self.L + n_arrow
        J = np.zeros((m, self.n))
        rows = np.arange(n_imu).reshape(-1, 6)
        J[rows[:, :, None], self.imu_cols[:, None, :]] = J_imu.numpy()
        o = n_imu
        J[(o + np.arange(n_rng))[:, None], self.rng_cols] = J_rng.numpy()
        o += n_rng
        J[(o + np.arange(n_bar))[:, None], self.bar_cols] = J_bar.numpy()
        o += n_bar
        J[(o + np.arange(5 * self.K))[:, None], np.repeat(self.norm_cols, 5, axis=0)] = J_norm.numpy()
        o += 5 * self.K
        # zero-mean prior on the range-bias parameters (range_bias_prior_std): linear
        J[o + np.arange(self.A * self.L), self.o_uwb + np.arange(self.A * self.L)] = self.offset_prior_w
        r_off = (torch.as_tensor(x)[self.o_uwb: self.o_bar].numpy() - self.offset_prior_mean) * self.offset_prior_w
        o += self.A * self.L
        J[o: o + n_arrow, self.o_uwb:] = self.arrow_rows
        r_arrow = self.arrow_rows @ (torch.as_tensor(x)[self.o_uwb:].numpy() - self.arrow_mean)
        r_rng = r_rng.numpy()
        if self.robust_scale > 0:
            # IRLS: the Huber loss as least squares with weights w(r) at the current residuals
            root_w = np.sqrt(huber_weight(r_rng, self.robust_scale))
            r_rng = r_rng * root_w
            J[n_imu: n_imu + n_rng] *= root_w[:, None]
        r = np.concatenate([r_imu.reshape(-1).numpy(), r_rng, r_bar.numpy(), r_norm.numpy(), r_off, r_arrow])
        return r, J
