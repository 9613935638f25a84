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

Written on Python floats: it runs once per 200 Hz step on 3-vectors, where numpy's per-call cost
would dominate.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.rotation import STANDARD_GRAVITY

G = STANDARD_GRAVITY  # m/s²
MIN_PATH_SPEED_DIVISOR = 0.2   # lower bound of 1 − κn·ξ in η̇ = t·v / (1 − κn·ξ): at most 5× the tangential speed
MIN_VERTICAL_ACCEL = 0.1       # m/s², the least upward thrust component the tilt limit is computed from

__all__ = ["ControllerConfig", "PathFollowingController", "ControlCommand"]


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
        self.reset()

    def reset(self):
        """Zero the integrators."""
        self._int_xi1 = self._int_xi2 = 0.0
        self._int_speed = 0.0

    def command(self, p, v, R, dt: float, track=None) -> ControlCommand:
        """One step: p (3,) m, v (3,) m/s, R (3, 3) body → world, dt s (integration period).

        track: (η, p − σ(λ*)) of p from ``path.track`` if the caller has it already."""
        c = self.config
        path = self.path
        if track is None:
            track = path.track(p, self.eta)
        eta = float(track[0])
        self.eta = eta
        tx, ty, tz, nx, ny, nz, bx, by, bz, kx, ky, kz = path.frame_at(eta).tolist()
        ex, ey, ez = track[1].tolist()
        vx, vy, vz = v.tolist()
        xi1 = ex * nx + ey * ny + ez * nz
        xi2 = ex * bx + ey * by + ez * bz
        xd1 = vx * nx + vy * ny + vz * nz
        xd2 = vx * bx + vy * by + vz * bz
        eta_dot = (vx * tx + vy * ty + vz * tz) / max(1.0 - (kx * ex + ky * ey + kz * ez), MIN_PATH_SPEED_DIVISOR)

        # linear controllers on the transformed subsystems
        speed_err = c.reference_speed - eta_dot
        lim = c.tangential_integral_limit
        self._int_speed = min(max(self._int_speed + speed_err * dt, -lim), lim)
        u_eta = c.tangential_kp * speed_err + c.tangential_ki * self._int_speed
        lim = c.transversal_integral_limit
        self._int_xi1 = min(max(self._int_xi1 + xi1 * dt, -lim), lim)
        self._int_xi2 = min(max(self._int_xi2 + xi2 * dt, -lim), lim)
        u1 = -c.transversal_kp * xi1 - c.transversal_kd * xd1 - c.transversal_ki * self._int_xi1
        u2 = -c.transversal_kp * xi2 - c.transversal_kd * xd2 - c.transversal_ki * self._int_xi2

        ed2 = eta_dot * eta_dot
        ax = u_eta * tx + u1 * nx + u2 * bx + kx * ed2
        ay = u_eta * ty + u1 * ny + u2 * by + ky * ed2
        az = u_eta * tz + u1 * nz + u2 * bz + kz * ed2
        norm = math.sqrt(ax * ax + ay * ay + az * az)
        if norm > c.max_acceleration:
            s = c.max_acceleration / norm
            ax, ay, az = ax * s, ay * s, az * s
        fx, fy, fz = ax, ay, az + G
        horiz = math.hypot(fx, fy)
        max_h = max(fz, MIN_VERTICAL_ACCEL) * math.tan(c.max_tilt)
        if horiz > max_h:
            s = max_h / horiz
            fx, fy = fx * s, fy * s
        zx, zy, zz = _unit(fx, fy, fz)
        R_des = _rotation_from_z(zx, zy, zz)

        # body-rate feed-forward: rotation rate of the feed-forward thrust direction along the path
        k1 = path.frame_at(eta + c.feedforward_step)
        a0 = _unit(kx * ed2, ky * ed2, kz * ed2 + G)
        a1 = _unit(float(k1[9]) * ed2, float(k1[10]) * ed2, float(k1[11]) * ed2 + G)
        rate = eta_dot / c.feedforward_step
        dzx, dzy, dzz = (a1[0] - a0[0]) * rate, (a1[1] - a0[1]) * rate, (a1[2] - a0[2]) * rate
        wfx = a0[1] * dzz - a0[2] * dzy
        wfy = a0[2] * dzx - a0[0] * dzz
        wfz = a0[0] * dzy - a0[1] * dzx
        w_ff = R.T @ np.array([wfx, wfy, wfz])

        E = R_des.T @ R
        e_R = 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
        body_rate = -c.attitude_gain * e_R + w_ff
        thrust = fx * float(R[0, 2]) + fy * float(R[1, 2]) + fz * float(R[2, 2])
        return ControlCommand(thrust=max(thrust, 0.0), body_rate=body_rate, eta=eta, eta_dot=eta_dot,
                              xi=(xi1, xi2), xi_dot=(xd1, xd2))


def _unit(x, y, z):
    n = math.sqrt(x * x + y * y + z * z)
    return x / n, y / n, z / n


def _rotation_from_z(zx, zy, zz):
    """R_des (3, 3) with third column z (unit) and yaw ψ = 0: y = z × e_x normalised, x = y × z."""
    yx, yy, yz = _unit(0.0, zz, -zy)
    xx = yy * zz - yz * zy
    xy = yz * zx - yx * zz
    xz = yx * zy - yy * zx
    return np.array([[xx, yx, zx], [xy, yy, zy], [xz, yz, zz]])
