"""Rigid-body quadcopter with a rate-controlled inner loop (appendix D's plant).

State: position p (3,) m and velocity v (3,) m/s in the world frame (z up), attitude R (3, 3)
body → world, body rates ω (3,) rad/s, mass-normalised collective thrust T m/s².

The inner loop (motor controller + rotor dynamics, appendix D) tracks the attitude controller's
commands (T_cmd, ω_cmd) as first-order lags with time constants τ_T and τ_ω:

    ṗ = v,  v̇ = R e₃ T + g − d v,  Ṙ = R [[ω]]×,  ω̇ = (ω_cmd − ω)/τ_ω,  Ṫ = (T_cmd − T)/τ_T,

with g = (0, 0, −9.81) m/s² and linear drag d (1/s). Integrated at the IMU rate with the lags
solved exactly over each step and the rotation by the SO(3) exponential. The accelerometer
measures the specific force in the body frame, f = Rᵀ(v̇ − g) = T e₃ − d Rᵀ v.
"""
from __future__ import annotations

import math

import numpy as np

from protocol.rotation import GRAVITY as _G, STANDARD_GRAVITY, quaternion_matrix_rows

GRAVITY = np.array(_G)

__all__ = ["Quadcopter", "GRAVITY"]


class Quadcopter:
    """The simulated vehicle. ``step(T_cmd, ω_cmd, n)`` advances n IMU periods.

    Parameters: dt (s, the integration/IMU period), rate_time_constant τ_ω (s),
    thrust_time_constant τ_T (s), drag d (1/s), initial position (3,) m.

    The integration runs on Python floats with a unit quaternion: at 1 kHz the per-step cost of
    numpy's small-array calls would dominate the whole closed loop.
    """

    def __init__(self, dt: float, rate_time_constant: float, thrust_time_constant: float, drag: float, position):
        self.dt = float(dt)
        self.drag = float(drag)
        self._a_w = math.exp(-self.dt / rate_time_constant)
        self._a_t = math.exp(-self.dt / thrust_time_constant)
        self._p = [float(x) for x in position]
        self._v = [0.0, 0.0, 0.0]
        self._q = [1.0, 0.0, 0.0, 0.0]
        self._w = [0.0, 0.0, 0.0]
        self.thrust = STANDARD_GRAVITY
        self.time = 0.0

    @property
    def p(self) -> np.ndarray:
        """Position (3,) m, world."""
        return np.array(self._p)

    @property
    def v(self) -> np.ndarray:
        """Velocity (3,) m/s, world."""
        return np.array(self._v)

    @property
    def q(self) -> np.ndarray:
        """Attitude quaternion (w, x, y, z), body → world."""
        return np.array(self._q)

    @property
    def R(self) -> np.ndarray:
        """Attitude (3, 3), body → world."""
        return np.array(quaternion_matrix_rows(*self._q))

    @property
    def w(self) -> np.ndarray:
        """Body rates (3,) rad/s."""
        return np.array(self._w)

    def set_state(self, p=None, v=None, q=None, w=None):
        """Overwrite parts of the state (tests, initial conditions)."""
        if p is not None:
            self._p = [float(x) for x in p]
        if v is not None:
            self._v = [float(x) for x in v]
        if q is not None:
            n = math.sqrt(sum(float(x) ** 2 for x in q))
            self._q = [float(x) / n for x in q]
        if w is not None:
            self._w = [float(x) for x in w]

    def step(self, thrust_cmd: float, rate_cmd, n: int):
        """Advance n periods of dt with constant commands (thrust_cmd m/s², rate_cmd (3,) rad/s).

        Returns (specific_force, body_rate), each a list of n (x, y, z) tuples: the true
        accelerometer (m/s², body) and gyro (rad/s) values at the end of each period.
        """
        dt, drag, g = self.dt, self.drag, -STANDARD_GRAVITY
        a_w, a_t = self._a_w, self._a_t
        px, py, pz = self._p
        vx, vy, vz = self._v
        qw, qx, qy, qz = self._q
        wx, wy, wz = self._w
        cx, cy, cz = float(rate_cmd[0]), float(rate_cmd[1]), float(rate_cmd[2])
        T = self.thrust
        Tc = float(thrust_cmd)
        h = 0.5 * dt * dt
        forces, rates = [], []
        for _ in range(n):
            nwx = cx + (wx - cx) * a_w
            nwy = cy + (wy - cy) * a_w
            nwz = cz + (wz - cz) * a_w
            nT = Tc + (T - Tc) * a_t
            # rotate by the mean rate over the step: q ← q ⊗ exp(ω̄ dt / 2)
            rx, ry, rz = 0.25 * dt * (wx + nwx), 0.25 * dt * (wy + nwy), 0.25 * dt * (wz + nwz)
            th = math.sqrt(rx * rx + ry * ry + rz * rz)
            if th > 1e-12:
                s = math.sin(th) / th
                c = math.cos(th)
            else:
                s, c = 1.0, 1.0
            rx, ry, rz = rx * s, ry * s, rz * s
            qw, qx, qy, qz = (
                qw * c - qx * rx - qy * ry - qz * rz,
                qw * rx + qx * c + qy * rz - qz * ry,
                qw * ry - qx * rz + qy * c + qz * rx,
                qw * rz + qx * ry - qy * rx + qz * c,
            )
            Tm = 0.5 * (T + nT)
            # body z axis in the world (third column of R)
            zx = 2.0 * (qx * qz + qw * qy)
            zy = 2.0 * (qy * qz - qw * qx)
            zz = 1.0 - 2.0 * (qx * qx + qy * qy)
            ax = zx * Tm - drag * vx
            ay = zy * Tm - drag * vy
            az = zz * Tm + g - drag * vz
            px += dt * vx + h * ax
            py += dt * vy + h * ay
            pz += dt * vz + h * az
            vx += dt * ax
            vy += dt * ay
            vz += dt * az
            wx, wy, wz, T = nwx, nwy, nwz, nT
            # specific force in the body frame: T e3 − d Rᵀ v
            r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
            r10 = 2.0 * (qx * qy + qw * qz)
            r20 = 2.0 * (qx * qz - qw * qy)
            r01 = 2.0 * (qx * qy - qw * qz)
            r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
            r21 = 2.0 * (qy * qz + qw * qx)
            bvx = r00 * vx + r10 * vy + r20 * vz
            bvy = r01 * vx + r11 * vy + r21 * vz
            bvz = zx * vx + zy * vy + zz * vz
            forces.append((-drag * bvx, -drag * bvy, T - drag * bvz))
            rates.append((wx, wy, wz))
        nq = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        self._p = [px, py, pz]
        self._v = [vx, vy, vz]
        self._q = [qw * nq, qx * nq, qy * nq, qz * nq]
        self._w = [wx, wy, wz]
        self.thrust = T
        self.time += n * dt
        return forces, rates
