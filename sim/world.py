"""The simulated world: vehicle, sensors and the NLOS bias field, stepped at the control rate.

One control period (1/``control_rate`` s) of ``World.step(thrust, body_rate)``:
  * the quadcopter is integrated over the IMU samples of that period (``sim.quadcopter``);
  * the IMU gives specific force (m/s², body) and body rates (rad/s) per sample, plus white noise
    Σacc, Σgyr (appendix C);
  * the barometer, when due (50 Hz), gives altitude + a slowly drifting offset (random walk) +
    white noise Σbar;
  * the UWB radio, when due (200 Hz, anchors in round robin), gives ‖p_a − p‖ + antenna offset +
    NLOS bias + LOS white noise Σuwb + NLOS noise (``sim.bias_field``);
  * with the realistic error model of the scenario (``sim.sensor_errors``, off in A and B): IMU
    biases and low-pass, and the UWB's drawn offsets, skewed excess, non-repeatable NLOS error,
    outliers, orientation bias and packet loss;
  * the scenario's environment changes: an obstacle moves once the vehicle has flown N laps.

The thesis's draws come from one ``numpy.random.Generator`` seeded with ``seed``, in a fixed
order; the realistic UWB and IMU models draw from their own, seeded with ``[seed, 1]`` and
``[seed, 2]``; so the same seed (and the same commands) gives the same flight, and switching one
realistic part on or off never changes the draws of the others.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.bias_field import BiasField
from sim.quadcopter import Quadcopter
from sim.sensor_errors import ImuErrors, UwbErrors, imu_enabled, uwb_enabled

__all__ = ["World", "Measurements", "RangeMeasurement", "CONTROL_RATE"]

CONTROL_RATE = 200.0
NORMALS_BLOCK = 4096  # standard normals of the thesis's stream drawn at once (World._normals)


@dataclass
class RangeMeasurement:
    """One UWB range: time s, anchor index, range m, and the simulator's truth: whether the
    anchor–tag segment was in line of sight, and the range error z − ‖p_a − p‖ (m)."""

    time: float
    anchor: int
    range: float
    los: bool
    error: float


@dataclass
class Measurements:
    """What the sensors produced in one control period.

    imu_time (n,) s; accel (n, 3) m/s² body; gyro (n, 3) rad/s; baro: (time s, altitude m) or
    None; range: RangeMeasurement or None.
    """

    imu_time: np.ndarray
    accel: np.ndarray
    gyro: np.ndarray
    baro: tuple | None
    range: RangeMeasurement | None


class World:
    """The simulation of one flight of a scenario (see module doc)."""

    def __init__(self, scenario, path, seed: int, control_rate: float = CONTROL_RATE):
        s = scenario.sensors
        self.scenario = scenario
        self.path = path
        self.rng = np.random.default_rng(seed)
        self.control_period = 1.0 / control_rate
        ratio = s.imu_rate / control_rate
        self.imu_per_step = int(round(ratio))
        if self.imu_per_step < 1 or abs(ratio - self.imu_per_step) > 1e-9:
            raise ValueError(f"imu_rate {s.imu_rate} Hz must be a whole multiple of the control rate {control_rate} Hz")
        veh = scenario.vehicle
        start = scenario.waypoints[0] + veh.start_offset
        self.vehicle = Quadcopter(1.0 / s.imu_rate, veh.rate_time_constant, veh.thrust_time_constant, veh.drag, start)
        self.noise = bool(scenario.bias_noise)
        self.bias_field = BiasField(scenario, path)
        self.time = 0.0
        self._step_index = 0
        self._baro_period = 1.0 / s.baro_rate
        self._uwb_period = 1.0 / s.uwb_rate
        self._next_baro = self._baro_period
        self._next_uwb = self._uwb_period
        self._next_anchor = 0
        self.baro_offset = float(s.baro_initial_offset)
        self._eta = float(path.path_variable(start)[0])
        n = self.imu_per_step
        self._imu_dt = np.arange(1, n + 1) / s.imu_rate
        self._buffer, self._buffer_next = np.zeros(0), 0   # the thesis's normals, drawn ahead (_normals)
        self._baro_walk = s.baro_drift * math.sqrt(self._baro_period)  # m per barometer sample of the offset's walk
        self._anchor_rows = [tuple(float(x) for x in row) for row in scenario.anchor_positions]
        self._acc_std = s.accel_noise if self.noise else 0.0
        self._gyr_std = s.gyro_noise if self.noise else 0.0
        # the realistic error model (None where the scenario leaves it off)
        self.uwb_errors = (UwbErrors(s.uwb, scenario.anchor_positions, scenario.obstacles,
                                     np.random.default_rng([seed, 1]), self.noise)
                           if uwb_enabled(s.uwb) or self.bias_field.has_random else None)
        self.imu_errors = (ImuErrors(s.imu, s.imu_rate, np.random.default_rng([seed, 2]))
                           if imu_enabled(s.imu) else None)
        self._orientation = s.uwb.orientation_amplitude > 0
        self._changes = sorted(scenario.changes, key=lambda c: c.after_lap)
        self._eta_unwrapped = self._eta if self._eta < 0.5 * path.length else self._eta - path.length
        #: laps of the true path variable completed (tracked when the scenario has changes)
        self.true_laps = 0

    @property
    def range_offsets(self) -> np.ndarray:
        """(A,) constant range offset of each anchor, m: ``antenna_offset`` + the offset drawn for
        this seed (``[sensors.uwb] offset_range``)."""
        drawn = self.uwb_errors.offsets if self.uwb_errors is not None else 0.0
        return np.asarray(self.scenario.antenna_offsets) + drawn

    @property
    def accel_bias(self) -> np.ndarray:
        """(3,) current accelerometer bias, m/s² (zeros without the IMU model)."""
        return self.imu_errors.accel_bias.copy() if self.imu_errors is not None else np.zeros(3)

    @property
    def gyro_bias(self) -> np.ndarray:
        """(3,) current gyroscope bias, rad/s (zeros without the IMU model)."""
        return self.imu_errors.gyro_bias.copy() if self.imu_errors is not None else np.zeros(3)

    # ----------------------------------------------------------------- truth
    @property
    def position(self) -> np.ndarray:
        return self.vehicle.p

    @property
    def velocity(self) -> np.ndarray:
        return self.vehicle.v

    @property
    def attitude(self) -> np.ndarray:
        return self.vehicle.R

    @property
    def body_rate(self) -> np.ndarray:
        return self.vehicle.w

    @property
    def true_path_variable(self) -> float:
        """η of the true position at the last range (tracked in match/mismatch modes only), m."""
        return self._eta

    # ----------------------------------------------------------------- stepping
    def _normals(self, k: int) -> int:
        """Index of the next k standard normals of the thesis's stream in ``self._buffer``.

        The stream is drawn in blocks (one call per NORMALS_BLOCK numbers instead of several
        per period); a Generator's standard normals drawn as one array are the same numbers, in
        the same order, as drawn one by one, so the flight is unchanged."""
        i = self._buffer_next
        left = self._buffer.shape[0] - i
        if k > left:
            self._buffer = np.concatenate([self._buffer[i:], self.rng.standard_normal(max(NORMALS_BLOCK, k - left))])
            i = 0
        self._buffer_next = i + k
        return i

    def step(self, thrust: float, body_rate_cmd) -> Measurements:
        """Advance one control period with the commands (m/s², (3,) rad/s); returns the sensors'
        output over the period, time-stamped."""
        n = self.imu_per_step
        noise = self.noise
        if noise:  # white IMU noise, added by the integration to each sample (row: 3 accel, 3 gyro)
            i = self._normals(6 * n)  # first: it may draw a new block
            accel, gyro = self.vehicle.step(thrust, body_rate_cmd, n, (self._buffer, i, self._acc_std, self._gyr_std))
        else:
            accel, gyro = self.vehicle.step(thrust, body_rate_cmd, n)
        t0 = self.time
        self._step_index += 1
        self.time = self._step_index * self.control_period
        if self.imu_errors is not None:
            accel, gyro = self.imu_errors.apply(accel, gyro, self.control_period)
        imu_time = t0 + self._imu_dt
        t = self.time
        baro = None
        s = self.scenario.sensors
        state = self.vehicle._state
        if t + 1e-9 >= self._next_baro:
            self._next_baro += self._baro_period
            if noise:
                i = self._normals(2)
                buf = self._buffer
                self.baro_offset += self._baro_walk * float(buf[i])
                z = float(state[2]) + self.baro_offset + s.baro_noise * float(buf[i + 1])
            else:
                z = float(state[2]) + self.baro_offset
            baro = (t, z)
        rng_meas = None
        if t + 1e-9 >= self._next_uwb:
            self._next_uwb += self._uwb_period
            a = self._next_anchor
            self._next_anchor = (a + 1) % self.scenario.n_anchors
            p = state[0:3].copy()
            if self.bias_field.mode != "field" or self._changes:  # the true η: profiles, lap count
                self._track_true_eta(p)
            white = 0.0
            if noise:  # drawn for a lost range too
                i = self._normals(1)  # before reading the buffer: it may draw a new block
                white = float(self._buffer[i])
            errors = self.uwb_errors
            if errors is None or not errors.dropped():
                bias, std, rnd, los = self.bias_field.terms(a, p, self._eta)
                ax, ay, az = self._anchor_rows[a]
                dx, dy, dz = ax - float(state[0]), ay - float(state[1]), az - float(state[2])
                true_range = math.sqrt(dx * dx + dy * dy + dz * dz)
                err = bias
                if noise:
                    err += math.hypot(s.uwb_noise, std) * white
                if errors is not None:
                    err += errors.error(a, p, self.vehicle.R if self._orientation else None, rnd)
                rng_meas = RangeMeasurement(t, a, true_range + err, los, err)
        return Measurements(imu_time, accel, gyro, baro, rng_meas)

    def _track_true_eta(self, p) -> None:
        """Update the true η, count the true laps and apply the environment changes that are due."""
        L = self.path.length
        eta = self.path.closest_one(p, self._eta, 0.5)[0]
        self._eta_unwrapped += (eta - self._eta + 0.5 * L) % L - 0.5 * L
        self._eta = eta
        self.true_laps = max(self.true_laps, int(np.floor(self._eta_unwrapped / L)))
        while self._changes and self.true_laps >= self._changes[0].after_lap:
            change = self._changes.pop(0)
            self.bias_field.move_obstacle(change.obstacle, change.move_by)
