"""Path-following controller (section 3-2, appendix D).

Outer loop: the position p and velocity v are mapped onto the reference path's Frenet–Serret
frame (t, n, b) at the closest point (2-3): the path variable η with its speed
η̇ = t·v / (1 − κn·ξ), and the transversal error ξ = (ξ₁, ξ₂) = ((p − σ)·n, (p − σ)·b) with its
rate ξ̇ ≈ (v·n, v·b). PID controllers stabilise the transversal subsystem, a PI controller makes η̇
track η̇_ref, and the inputs are mapped back (transverse feedback linearisation of the double
integrator that the fast inner loops make of the vehicle) to a desired acceleration

    a_des = u_η t + u_ξ₁ n + u_ξ₂ b + κn η̇²        (κn η̇²: the curvature feed-forward).

Attitude: the thrust direction of a_des − g with yaw ψ_des = 0 gives R_des; the body-rate command
is ω_cmd = −k_R e_R + ω_ff with e_R = ½ vee(R_desᵀR − RᵀR_des) and ω_ff the rotation rate of the
feed-forward thrust direction along the path at η̇; the collective thrust command (mass
normalised, m/s²) is the projection of a_des − g on the body z axis.

Compiled by numba (``control_law``; ``control_law.py_func`` is the same code in Python): it runs
once per 200 Hz step on 3-vectors, where numpy's per-call cost would dominate.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from uwb_ibe.protocol.path import frame_into, track_one
from uwb_ibe.protocol.rotation import STANDARD_GRAVITY

G = STANDARD_GRAVITY  # m/s²
MIN_PATH_SPEED_DIVISOR = 0.2   # lower bound of 1 − κn·ξ in η̇ = t·v / (1 − κn·ξ): at most 5× the tangential speed
MIN_VERTICAL_ACCEL = 0.1       # m/s², the least upward thrust component the tilt limit is computed from

__all__ = ["ControllerConfig", "PathFollowingController", "ControlCommand", "ControllerArrays", "command_into"]


class ControllerArrays(NamedTuple):
    """The controller as ``command_into`` takes it (``PathFollowingController.compiled_arrays``):
    gains (12,) (``control_law``), integrators (3,) (its own array, updated in place), eta (1,)
    its last η m (a copy: ``load_compiled_arrays`` takes it back), half: the samples of the ±0.5
    m search of ``track_one``; offset (3,), out (6,), body_rate (3,): scratch."""

    gains: np.ndarray
    integrators: np.ndarray
    eta: np.ndarray
    half: int
    offset: np.ndarray
    out: np.ndarray
    body_rate: np.ndarray


@dataclass(frozen=True)
class ControllerConfig:
    """Gains and limits. Units: transversal kp 1/s², kd 1/s, ki 1/s³; tangential kp 1/s, ki
    1/s²; attitude gain 1/s; max_tilt rad; max_acceleration m/s²; integrator clamps in m·s (ξ)
    and m (η); feedforward_step m (finite-difference step of the feed-forward rate)."""

    reference_speed: float = 1.5
    transversal_kp: float = 6.0
    transversal_kd: float = 4.0
    transversal_ki: float = 1.0
    tangential_kp: float = 2.0
    tangential_ki: float = 0.5
    attitude_gain: float = 10.0
    max_tilt: float = 0.6
    max_acceleration: float = 6.0
    transversal_integral_limit: float = 0.3
    tangential_integral_limit: float = 1.0
    feedforward_step: float = 0.05


@dataclass
class ControlCommand:
    """Output of one controller step: thrust (m/s², mass normalised), body_rate (3,) rad/s, and
    the path coordinates used: eta (m), eta_dot (m/s), xi (ξ₁, ξ₂) m, xi_dot (ξ̇₁, ξ̇₂) m/s."""

    thrust: float
    body_rate: np.ndarray
    eta: float
    eta_dot: float
    xi: tuple
    xi_dot: tuple


class PathFollowingController:
    """Appendix D's PFC. ``command(p, v, R, dt)`` → ControlCommand; state: integrators and η."""

    def __init__(self, path, config: ControllerConfig | None = None, eta: float = 0.0):
        self.path = path
        self.config = config or ControllerConfig()
        self.eta = float(eta)
        c = self.config  # the gains as control_law takes them (the config is frozen)
        self._gains = np.array([c.reference_speed, c.transversal_kp, c.transversal_kd, c.transversal_ki,
                                c.tangential_kp, c.tangential_ki, c.attitude_gain, c.max_tilt,
                                c.max_acceleration, c.transversal_integral_limit, c.tangential_integral_limit,
                                c.feedforward_step], dtype=np.float64)
        self.reset()

    def reset(self):
        """Zero the integrators."""
        self._integrators = np.zeros(3)  # ∫ξ₁ dt, ∫ξ₂ dt (m·s), ∫(η̇_ref − η̇) dt (m)

    def compiled_arrays(self) -> ControllerArrays:
        """The controller as ``command_into`` takes it (``ControllerArrays``)."""
        return ControllerArrays(self._gains, self._integrators, np.array([self.eta]), self.path.half_window(0.5),
                                np.empty(3), np.empty(6), np.empty(3))

    def load_compiled_arrays(self, arrays: ControllerArrays) -> None:
        """Take back the η of ``compiled_arrays`` after the compiled periods."""
        self.eta = float(arrays.eta[0])

    def command(self, p, v, R, dt: float, track=None) -> ControlCommand:
        """One step: p (3,) m, v (3,) m/s, R (3, 3) body → world, dt s (integration period).

        track: (η, p − σ(λ*)) of p from ``path.track`` if the caller has it already."""
        path = self.path
        if track is None:
            track = path.track(p, self.eta)
        eta = float(track[0])
        self.eta = eta
        out = np.empty(6)
        body_rate = np.empty(3)
        tables = path.compiled_tables()
        control_law(self._gains, self._integrators, eta, np.asarray(track[1], dtype=np.float64),
                    np.asarray(v, dtype=np.float64), np.ascontiguousarray(R, dtype=np.float64),
                    tables.frames, tables.step, tables.length, float(dt), out, body_rate)
        thrust, eta_dot, xi1, xi2, xd1, xd2 = out.tolist()
        return ControlCommand(thrust=thrust, body_rate=body_rate, eta=eta, eta_dot=eta_dot,
                              xi=(xi1, xi2), xi_dot=(xd1, xd2))


@njit(cache=True)
def _unit_k(x, y, z):
    n = math.sqrt(x * x + y * y + z * z)
    return x / n, y / n, z / n


@njit(cache=True)
def control_law(gains, integrators, eta, offset, v, R, frames, step, length, dt, out, body_rate):
    """The PFC of the module doc at path variable η (m) with the transversal offset
    p − σ(λ*) (3,) m, velocity v (3,) m/s and attitude R (3, 3).

    gains (12,): ``ControllerArrays.gains`` (the config's values in field order).
    integrators (3,): ∫ξ₁, ∫ξ₂ (m·s), ∫(η̇_ref − η̇) (m), updated in place. frames, step, length:
    the path's frame table (``ReferencePath.frame_at``). out (6,) ← (thrust m/s², η̇ m/s, ξ₁, ξ₂
    m, ξ̇₁, ξ̇₂ m/s); body_rate (3,) ← ω_cmd rad/s."""
    reference_speed, kp_x, kd_x, ki_x, kp_t, ki_t, k_att, max_tilt, max_acc, lim_x, lim_t, ff_step = (
        gains[0], gains[1], gains[2], gains[3], gains[4], gains[5], gains[6], gains[7], gains[8], gains[9],
        gains[10], gains[11])
    fr = np.empty(12)
    frame_into(frames, step, length, eta, fr)
    tx, ty, tz, nx, ny, nz, bx, by, bz, kx, ky, kz = (fr[0], fr[1], fr[2], fr[3], fr[4], fr[5], fr[6], fr[7],
                                                      fr[8], fr[9], fr[10], fr[11])
    ex, ey, ez = offset[0], offset[1], offset[2]
    vx, vy, vz = v[0], v[1], v[2]
    xi1 = ex * nx + ey * ny + ez * nz
    xi2 = ex * bx + ey * by + ez * bz
    xd1 = vx * nx + vy * ny + vz * nz
    xd2 = vx * bx + vy * by + vz * bz
    eta_dot = (vx * tx + vy * ty + vz * tz) / max(1.0 - (kx * ex + ky * ey + kz * ez), MIN_PATH_SPEED_DIVISOR)

    # linear controllers on the transformed subsystems
    speed_err = reference_speed - eta_dot
    integrators[2] = min(max(integrators[2] + speed_err * dt, -lim_t), lim_t)
    u_eta = kp_t * speed_err + ki_t * integrators[2]
    integrators[0] = min(max(integrators[0] + xi1 * dt, -lim_x), lim_x)
    integrators[1] = min(max(integrators[1] + xi2 * dt, -lim_x), lim_x)
    u1 = -kp_x * xi1 - kd_x * xd1 - ki_x * integrators[0]
    u2 = -kp_x * xi2 - kd_x * xd2 - ki_x * integrators[1]

    ed2 = eta_dot * eta_dot
    ax = u_eta * tx + u1 * nx + u2 * bx + kx * ed2
    ay = u_eta * ty + u1 * ny + u2 * by + ky * ed2
    az = u_eta * tz + u1 * nz + u2 * bz + kz * ed2
    norm = math.sqrt(ax * ax + ay * ay + az * az)
    if norm > max_acc:
        s = max_acc / norm
        ax, ay, az = ax * s, ay * s, az * s
    fx, fy, fz = ax, ay, az + G
    horiz = math.hypot(fx, fy)
    max_h = max(fz, MIN_VERTICAL_ACCEL) * math.tan(max_tilt)
    if horiz > max_h:
        s = max_h / horiz
        fx, fy = fx * s, fy * s
    zx, zy, zz = _unit_k(fx, fy, fz)
    # R_des with third column z and yaw ψ = 0: y = z × e_x normalised, x = y × z
    yx, yy, yz = _unit_k(0.0, zz, -zy)
    xx = yy * zz - yz * zy
    xy = yz * zx - yx * zz
    xz = yx * zy - yy * zx

    # body-rate feed-forward: rotation rate of the feed-forward thrust direction along the path
    k1 = np.empty(12)
    frame_into(frames, step, length, eta + ff_step, k1)
    a0x, a0y, a0z = _unit_k(kx * ed2, ky * ed2, kz * ed2 + G)
    a1x, a1y, a1z = _unit_k(k1[9] * ed2, k1[10] * ed2, k1[11] * ed2 + G)
    rate = eta_dot / ff_step
    dzx, dzy, dzz = (a1x - a0x) * rate, (a1y - a0y) * rate, (a1z - a0z) * rate
    wfx = a0y * dzz - a0z * dzy
    wfy = a0z * dzx - a0x * dzz
    wfz = a0x * dzy - a0y * dzx

    # e_R = ½ vee(R_desᵀR − RᵀR_des), E = R_desᵀ R with R_des = [x y z] (columns)
    E = np.empty((3, 3))
    for j in range(3):
        E[0, j] = xx * R[0, j] + xy * R[1, j] + xz * R[2, j]
        E[1, j] = yx * R[0, j] + yy * R[1, j] + yz * R[2, j]
        E[2, j] = zx * R[0, j] + zy * R[1, j] + zz * R[2, j]
    e0 = 0.5 * (E[2, 1] - E[1, 2])
    e1 = 0.5 * (E[0, 2] - E[2, 0])
    e2 = 0.5 * (E[1, 0] - E[0, 1])
    for i in range(3):  # ω_ff = Rᵀ w_ff
        body_rate[i] = -k_att * (e0, e1, e2)[i] + (R[0, i] * wfx + R[1, i] * wfy + R[2, i] * wfz)
    thrust = fx * R[0, 2] + fy * R[1, 2] + fz * R[2, 2]
    out[0] = max(thrust, 0.0)
    out[1] = eta_dot
    out[2], out[3], out[4], out[5] = xi1, xi2, xd1, xd2


@njit(cache=True, inline="always")
def command_into(ctl, path, position, v, R, dt, track, tracked, cmd):
    """``PathFollowingController.command`` compiled, on ``ControllerArrays`` (updated in place):
    the closest point of position (3,) m near the last η (``track_one``) unless tracked (track
    (7,) then holds it), the control law with v (3,) m/s, R (3, 3), dt s on the path's tables;
    cmd (10,) ← [thrust m/s², ω_cmd (3,) rad/s, η m, η̇ m/s, ξ₁, ξ₂ m, ξ̇₁, ξ̇₂ m/s]."""
    # the fields taken out first and the tuples not read again (see uwb_ibe.sim.world.world_period)
    gains, integrators, last_eta, half, offset, out, body_rate = (ctl.gains, ctl.integrators, ctl.eta, ctl.half,
                                                                  ctl.offset, ctl.out, ctl.body_rate)
    table, padded_points, padded_sq, pad, step, length, frames = (path.table, path.padded_points, path.padded_sq,
                                                                  path.pad, path.step, path.length, path.frames)
    if not tracked:
        track_one(table, padded_points, padded_sq, pad, half, step, length, position[0], position[1], position[2],
                  last_eta[0], track)
    eta = track[0]
    last_eta[0] = eta
    offset[0], offset[1], offset[2] = track[1], track[2], track[3]
    control_law(gains, integrators, eta, offset, v, R, frames, step, length, dt, out, body_rate)
    cmd[0] = out[0]
    cmd[1], cmd[2], cmd[3] = body_rate[0], body_rate[1], body_rate[2]
    cmd[4] = eta
    cmd[5], cmd[6], cmd[7], cmd[8], cmd[9] = out[1], out[2], out[3], out[4], out[5]
