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
from typing import NamedTuple

import numpy as np
from numba import njit

from uwb_ibe.protocol.rotation import GRAVITY as _G, STANDARD_GRAVITY, quaternion_matrix_rows

GRAVITY = np.array(_G)

__all__ = ["Quadcopter", "GRAVITY", "VehicleState", "integrate"]


class VehicleState(NamedTuple):
    """The plant's mutable state (``Quadcopter.state_arrays``): x (14,) the state ``integrate``
    advances (its docstring), clock (1,) the vehicle's time s."""

    x: np.ndarray
    clock: np.ndarray


class Quadcopter:
    """The simulated vehicle. ``step(T_cmd, ω_cmd, n)`` advances n IMU periods.

    Parameters: dt (s, the integration/IMU period), rate_time_constant τ_ω (s),
    thrust_time_constant τ_T (s), drag d (1/s), initial position (3,) m.

    The integration (``integrate``) is compiled by numba and runs on scalars with a unit
    quaternion: at 1 kHz the per-step cost of numpy's small-array calls would dominate the whole
    closed loop.
    """

    def __init__(self, dt: float, rate_time_constant: float, thrust_time_constant: float, drag: float, position):
        self.dt = float(dt)
        self.drag = float(drag)
        self._a_w = math.exp(-self.dt / rate_time_constant)
        self._a_t = math.exp(-self.dt / thrust_time_constant)
        # p (3), v (3), q (4: w, x, y, z), ω (3), T: the state ``integrate`` advances in place
        self._state = np.zeros(14)
        self._state[0:3] = [float(x) for x in position]
        self._state[6] = 1.0
        self._state[13] = STANDARD_GRAVITY
        self.time = 0.0
        # a plain tuple: numba's dispatch types a NamedTuple argument in Python, tens of µs a call
        self._constants = (self.dt, self.drag, self._a_w, self._a_t)

    @property
    def state(self) -> np.ndarray:
        """The (14,) state ``integrate`` advances (the live array: read it, do not write it)."""
        return self._state

    def compiled_tables(self) -> tuple:
        """The constants of ``integrate``: (dt s, drag 1/s, a_w, a_t)."""
        return self._constants

    def state_arrays(self) -> VehicleState:
        """The state for the compiled kernels: x is this vehicle's own state array (written in
        place), clock a copy of the time (``load_state_arrays`` takes it back)."""
        return VehicleState(self._state, np.array([self.time]))

    def load_state_arrays(self, state: VehicleState) -> None:
        """Take back the state of ``state_arrays`` after the kernels have advanced it."""
        if state.x is not self._state:
            self._state[:] = state.x
        self.time = float(state.clock[0])

    @property
    def p(self) -> np.ndarray:
        """Position (3,) m, world."""
        return self._state[0:3].copy()

    @property
    def v(self) -> np.ndarray:
        """Velocity (3,) m/s, world."""
        return self._state[3:6].copy()

    @property
    def q(self) -> np.ndarray:
        """Attitude quaternion (w, x, y, z), body → world."""
        return self._state[6:10].copy()

    @property
    def R(self) -> np.ndarray:
        """Attitude (3, 3), body → world."""
        return np.array(quaternion_matrix_rows(*self._state[6:10].tolist()))

    @property
    def w(self) -> np.ndarray:
        """Body rates (3,) rad/s."""
        return self._state[10:13].copy()

    def position_velocity_attitude(self):
        """(p (3,) m, v (3,) m/s, q (4,) (w, x, y, z)): views of one copy of the state."""
        state = self._state.copy()
        return state[0:3], state[3:6], state[6:10]

    @property
    def thrust(self) -> float:
        """Mass-normalised collective thrust T, m/s²."""
        return float(self._state[13])

    @thrust.setter
    def thrust(self, value: float):
        self._state[13] = float(value)

    def set_state(self, p=None, v=None, q=None, w=None):
        """Overwrite parts of the state (tests, initial conditions)."""
        if p is not None:
            self._state[0:3] = [float(x) for x in p]
        if v is not None:
            self._state[3:6] = [float(x) for x in v]
        if q is not None:
            n = math.sqrt(sum(float(x) ** 2 for x in q))
            self._state[6:10] = [float(x) / n for x in q]
        if w is not None:
            self._state[10:13] = [float(x) for x in w]

    def step(self, thrust_cmd: float, rate_cmd, n: int, imu_noise=None):
        """Advance n periods of dt with constant commands (thrust_cmd m/s², rate_cmd (3,) rad/s).

        Returns (specific_force, body_rate), each an (n, 3) array: the true accelerometer
        (m/s², body) and gyro (rad/s) values at the end of each period — with white noise added
        if imu_noise = (normals (K,), start, σ_acc m/s², σ_gyr rad/s) is given: sample k gets
        σ_acc·normals[start + 6k : +3] and σ_gyr·normals[start + 6k + 3 : +3].
        """
        state = self._state
        forces = np.empty((n, 3))
        rates = np.empty((n, 3))
        integrate(state, (float(thrust_cmd), float(rate_cmd[0]), float(rate_cmd[1]), float(rate_cmd[2])), n,
                  self._constants, forces, rates, imu_noise if imu_noise is not None else _NO_NOISE)
        self.time += n * self.dt
        return forces, rates


_NO_NOISE = (np.zeros(0), -1, 0.0, 0.0)


@njit(cache=True)
def integrate(state, command, n, plant, forces, rates, noise):
    """Integrate the plant (module doc) over n periods of dt with constant commands, in place.

    state (14,): p (3,) m, v (3,) m/s, unit quaternion q (w, x, y, z), ω (3,) rad/s, T m/s².
    command (T_cmd m/s², ω_cmd (3 scalars) rad/s); plant: (dt s, drag d 1/s, a_w = exp(−dt/τ_ω),
    a_t = exp(−dt/τ_T)) (``Quadcopter.compiled_tables``). forces, rates: (n, 3) outputs, the specific force
    T e₃ − d Rᵀ v (m/s², body) and ω (rad/s) at the end of each period; noise (normals (K,),
    start, σ_acc, σ_gyr): if start >= 0, white noise from normals added to them
    (``Quadcopter.step``). Compiled by numba; ``integrate.py_func`` is the same code in Python.
    """
    thrust_cmd, cx, cy, cz = command
    dt, drag, a_w, a_t = plant
    normals, start, acc_std, gyr_std = noise
    g = -STANDARD_GRAVITY
    px, py, pz = state[0], state[1], state[2]
    vx, vy, vz = state[3], state[4], state[5]
    qw, qx, qy, qz = state[6], state[7], state[8], state[9]
    wx, wy, wz = state[10], state[11], state[12]
    T = state[13]
    Tc = thrust_cmd
    h = 0.5 * dt * dt
    for k in range(n):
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
        forces[k, 0] = -drag * bvx
        forces[k, 1] = -drag * bvy
        forces[k, 2] = T - drag * bvz
        rates[k, 0] = wx
        rates[k, 1] = wy
        rates[k, 2] = wz
        if start >= 0:
            j = start + 6 * k
            for c3 in range(3):
                forces[k, c3] = forces[k, c3] + acc_std * normals[j + c3]
                rates[k, c3] = rates[k, c3] + gyr_std * normals[j + 3 + c3]
    nq = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    state[0], state[1], state[2] = px, py, pz
    state[3], state[4], state[5] = vx, vy, vz
    state[6], state[7], state[8], state[9] = qw * nq, qx * nq, qy * nq, qz * nq
    state[10], state[11], state[12] = wx, wy, wz
    state[13] = T
