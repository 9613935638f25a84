"""The simulated world: vehicle, sensors and the NLOS bias field, stepped at the control rate.

One control period (1/``control_rate`` s) of ``World.step(thrust, body_rate)``:
  * the quadcopter is integrated over the IMU samples of that period (``sim.quadcopter``);
  * the IMU gives specific force (m/s², body) and body rates (rad/s) per sample, plus white noise
    Σacc, Σgyr (appendix C);
  * the barometer, when due (50 Hz), gives altitude + a slowly drifting offset (random walk) +
    white noise Σbar;
  * the UWB radio, when due (200 Hz, anchors in round robin), gives ‖p_a − p‖ + antenna offset +
    NLOS bias + LOS white noise Σuwb + NLOS noise (``sim.bias_field``).

Every random draw comes from one ``numpy.random.Generator`` seeded with ``seed``, in a fixed
order, so the same seed (and the same commands) gives the same flight.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.bias_field import BiasField
from sim.quadcopter import Quadcopter

__all__ = ["World", "Measurements", "RangeMeasurement", "CONTROL_RATE"]

CONTROL_RATE = 200.0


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
        self._acc_std = s.accel_noise if self.noise else 0.0
        self._gyr_std = s.gyro_noise if self.noise else 0.0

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
    def step(self, thrust: float, body_rate_cmd) -> Measurements:
        """Advance one control period with the commands (m/s², (3,) rad/s); returns the sensors'
        output over the period, time-stamped."""
        n = self.imu_per_step
        forces, rates = self.vehicle.step(thrust, body_rate_cmd, n)
        t0 = self.time
        self._step_index += 1
        self.time = self._step_index * self.control_period
        rng = self.rng
        accel = np.asarray(forces)
        gyro = np.asarray(rates)
        if self.noise:
            noise = rng.standard_normal((n, 6))
            accel = accel + self._acc_std * noise[:, :3]
            gyro = gyro + self._gyr_std * noise[:, 3:]
        imu_time = t0 + self._imu_dt
        t = self.time
        baro = None
        s = self.scenario.sensors
        p = self.vehicle.p
        if t + 1e-9 >= self._next_baro:
            self._next_baro += self._baro_period
            if self.noise:
                self.baro_offset += s.baro_drift * np.sqrt(self._baro_period) * rng.standard_normal()
                z = p[2] + self.baro_offset + s.baro_noise * rng.standard_normal()
            else:
                z = p[2] + self.baro_offset
            baro = (t, float(z))
        rng_meas = None
        if t + 1e-9 >= self._next_uwb:
            self._next_uwb += self._uwb_period
            a = self._next_anchor
            self._next_anchor = (a + 1) % self.scenario.n_anchors
            if self.bias_field.mode != "field":  # the true η is needed only by the η-profiles
                self._eta = float(self.path.closest(p, eta_guess=self._eta, window=0.5).eta[0])
            bias, std, los = self.bias_field.bias_and_std(a, p, self._eta)
            diff = self.scenario.anchor_positions[a] - p
            true_range = float(np.sqrt(diff @ diff))
            err = bias
            if self.noise:
                err += np.hypot(s.uwb_noise, std) * rng.standard_normal()
            rng_meas = RangeMeasurement(t, a, true_range + err, los, err)
        return Measurements(imu_time, accel, gyro, baro, rng_meas)
