"""The simulated world: vehicle, sensors and the NLOS bias field, stepped at the control rate.

One control period (1/``control_rate`` s) of ``World.step(thrust, body_rate)``:
  * the quadcopter is integrated over the IMU samples of that period (``uwb_ibe.sim.quadcopter``);
  * the IMU gives specific force (m/s², body) and body rates (rad/s) per sample, plus white noise
    Σacc, Σgyr (appendix C);
  * the barometer, when due (50 Hz), gives altitude + a slowly drifting offset (random walk) +
    white noise Σbar;
  * the UWB radio, when due (200 Hz, anchors in round robin), gives ‖p_a − p‖ + antenna offset +
    NLOS bias + LOS white noise Σuwb + NLOS noise (``uwb_ibe.sim.bias_field``); with TDOA
    (``sensors.uwb_mode`` tdoa2 / tdoa3) the range difference of a pair (B, A) instead,
    ‖p − p_B‖ − ‖p − p_A‖ + e_B − e_A, e_X the error a two-way range of anchor X would have then
    (``tdoa_pair`` picks the pair);
  * with the realistic error model of the scenario (``uwb_ibe.sim.sensor_errors``, off in A and B): IMU
    biases and low-pass, and the UWB's drawn offsets, skewed excess, non-repeatable NLOS error,
    outliers, orientation bias and packet loss;
  * the scenario's environment changes: an obstacle moves once the vehicle has flown N laps.

The thesis's draws come from one ``numpy.random.Generator`` seeded with ``seed``, in a fixed
order; the realistic UWB and IMU models draw from their own, seeded with ``[seed, 1]`` and
``[seed, 2]``; so the same seed (and the same commands) gives the same flight, and switching one
realistic part on or off never changes the draws of the others.

The draws of one UWB measurement, in order: a TDoA3 pair's uniform (the UWB model's generator);
the white normal of the range (two-way), or of anchor B then of anchor A (TDOA), from the
thesis's stream, drawn for a lost measurement too; the loss chain's uniform; the realistic
error's draws of the anchor (two-way), or of B then of A (TDOA).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from uwb_ibe.protocol.path import PathTables, closest_local_one
from uwb_ibe.protocol.rotation import quaternion_matrix_into
from uwb_ibe.sim.bias_field import BiasField, FieldTables, range_terms
from uwb_ibe.sim.quadcopter import Quadcopter, VehicleState, integrate
from uwb_ibe.sim.sensor_errors import (NO_IMU_MODEL, NO_RNG, NO_UWB_MODEL, ImuErrors, ImuModel, UwbErrors, UwbModel,
                               imu_enabled, imu_errors_apply, loss_step, realistic_range_error, uwb_enabled)

__all__ = ["World", "Measurements", "RangeMeasurement", "CONTROL_RATE", "WorldTables", "WorldState", "WorldArrays",
           "SensorOutput", "world_period", "sensor_output", "RANGING_CODES", "RANGING_TWR", "RANGING_TDOA2",
           "RANGING_TDOA3", "tdoa_pair"]

CONTROL_RATE = 200.0
#: ``WorldTables.ranging``: how the tag measures (``sensors.uwb_mode``)
RANGING_TWR, RANGING_TDOA2, RANGING_TDOA3 = 0, 1, 2
RANGING_CODES = {"twr": RANGING_TWR, "tdoa2": RANGING_TDOA2, "tdoa3": RANGING_TDOA3}
NORMALS_BLOCK = 4096  # standard normals of the thesis's stream drawn at once (World.normals_ahead)


class WorldTables(NamedTuple):
    """The world's constants as ``world_period`` takes them (``World.compiled_tables``): the
    control, barometer and range periods s; the barometer offset's walk m per sample; σ_bar,
    σ_uwb m; σ_acc, σ_gyr per IMU sample (0 without noise); IMU samples per period; anchors A;
    half: samples on each side of the true η's ±0.5 m search; whether the thesis's noise is on,
    the orientation bias is on, the true η is tracked (``match``/``mismatch``), the realistic
    UWB and IMU models are on; ranging: ``RANGING_TWR``, ``RANGING_TDOA2`` or ``RANGING_TDOA3``;
    imu_dt (n,) s the IMU samples' times in a period; anchors (A, 3) m."""

    control_period: float
    baro_period: float
    uwb_period: float
    baro_walk: float
    baro_noise: float
    uwb_noise: float
    acc_std: float
    gyr_std: float
    imu_per_step: int
    n_anchors: int
    half: int
    noise: bool
    orientation: bool
    tracks_true_eta: bool
    uwb_on: bool
    imu_on: bool
    ranging: int
    imu_dt: np.ndarray
    anchors: np.ndarray


class WorldState(NamedTuple):
    """The world's own mutable state (``World.state_arrays``): f (6,) [time s, next barometer
    time s, next range time s, barometer offset m, true η m, its unwrapped value m]; i (4,)
    int64 [periods stepped, next anchor (TDoA2: next slot of the schedule), index of the next
    normal in the buffer, true laps]."""

    f: np.ndarray
    i: np.ndarray


class WorldArrays(NamedTuple):
    """Everything ``world_period`` reads and writes (``World.compiled_arrays``): the world's
    tables and state, the vehicle's state and constants, the buffer of the thesis's normals
    (K,), the bias field, the realistic UWB and IMU models (their generators go beside: a
    generator inside a tuple costs numba's dispatch ~100 µs), the path's tables."""

    tables: WorldTables
    state: WorldState
    vehicle: VehicleState
    plant: tuple
    normals: np.ndarray
    field: FieldTables
    uwb: UwbModel
    imu: ImuModel
    path: PathTables


class SensorOutput(NamedTuple):
    """What ``world_period`` gives of one period (``sensor_output``): accel (n, 3) m/s² and gyro
    (n, 3) rad/s the IMU samples, imu_time (n,) s their times; f (8,) [barometer due (1/0),
    altitude m, range due (1/0), anchor, range m, line of sight (1/0), range error m, reference
    anchor of a TDOA range difference (−1: a two-way range)]; the rest
    is scratch: raw_accel, raw_gyro (n, 3), parts (B,), pos (3,), rot (3, 3), track (7,)."""

    accel: np.ndarray
    gyro: np.ndarray
    imu_time: np.ndarray
    f: np.ndarray
    raw_accel: np.ndarray
    raw_gyro: np.ndarray
    parts: np.ndarray
    pos: np.ndarray
    rot: np.ndarray
    track: np.ndarray


def sensor_output(n_imu: int, n_boxes: int) -> SensorOutput:
    """A fresh ``SensorOutput`` for n_imu samples a period and n_boxes obstacles."""
    return SensorOutput(np.empty((n_imu, 3)), np.empty((n_imu, 3)), np.empty(n_imu), np.array([0.0] * 7 + [-1.0]),
                        np.empty((n_imu, 3)), np.empty((n_imu, 3)), np.empty(n_boxes), np.empty(3), np.empty((3, 3)),
                        np.empty(7))


@njit(cache=True, inline="always")
def world_period(world, uwb_rng, imu_rng, command, out):
    """``World.step`` of one control period compiled, on ``WorldArrays`` (updated in place) with
    the command (T_cmd m/s², ω_cmd (3 scalars) rad/s): the plant over the period's IMU samples
    with their white noise, the IMU model, the barometer when due, the range when due (the true
    η first, where tracked; then ``range_measurement``, or with TDOA the pair (``tdoa_pair``) and
    ``range_difference``); into out (``SensorOutput``). The thesis's normals are taken from the
    buffer, which must hold ``World.normals_per_period`` of them ahead (``World.normals_ahead``);
    uwb_rng, imu_rng: the models' generators (uwb_rng also draws TDoA3's pairs)."""
    # the fields taken out first and the tuples not read again: binding a tuple counts a reference
    # to every array it holds, and numba drops those counts only where the binding and its end
    # fall in one straight run of code (before any branch or call)
    tables, state, x, clock, plant, normals = (world.tables, world.state, world.vehicle.x, world.vehicle.clock,
                                               world.plant, world.normals)
    field, uwb, imu, path = world.field, world.uwb, world.imu, world.path
    raw_accel, raw_gyro, accel, gyro = out.raw_accel, out.raw_gyro, out.accel, out.gyro
    imu_time, o, pos, track = out.imu_time, out.f, out.pos, out.track
    f, i = state.f, state.i
    n = tables.imu_per_step
    start = -1
    if tables.noise:
        start = i[2]
        i[2] = start + 6 * n
    integrate(x, command, n, plant, raw_accel, raw_gyro, (normals, start, tables.acc_std, tables.gyr_std))
    clock[0] += n * plant[0]
    t0 = f[0]
    i[0] += 1
    t = i[0] * tables.control_period
    f[0] = t
    if tables.imu_on:
        imu_errors_apply(imu_rng, imu, tables.control_period, raw_accel, raw_gyro, accel, gyro)
    else:
        for k in range(n):
            for c in range(3):
                accel[k, c] = raw_accel[k, c]
                gyro[k, c] = raw_gyro[k, c]
    imu_dt = tables.imu_dt
    for k in range(n):
        imu_time[k] = t0 + imu_dt[k]
    o[0] = 0.0
    o[2] = 0.0
    if t + 1e-9 >= f[1]:
        f[1] += tables.baro_period
        if tables.noise:
            k = i[2]
            i[2] = k + 2
            f[3] += tables.baro_walk * normals[k]
            o[1] = x[2] + f[3] + tables.baro_noise * normals[k + 1]
        else:
            o[1] = x[2] + f[3]
        o[0] = 1.0
    if t + 1e-9 >= f[2]:
        f[2] += tables.uwb_period
        a = i[1]
        i[1] = (a + 1) % tables.n_anchors
        pos[0], pos[1], pos[2] = x[0], x[1], x[2]
        if tables.tracks_true_eta:
            track_true_eta(path, tables.half, state, pos, track)
        ranging = tables.ranging
        if ranging == RANGING_TWR:
            range_measurement(tables, state, x, normals, field, uwb, uwb_rng, a, out)
        else:
            u = uwb_rng.random() if ranging == RANGING_TDOA3 else 0.0
            b, r = tdoa_pair(ranging, a, tables.n_anchors, u)
            range_difference(tables, state, x, normals, field, uwb, uwb_rng, b, r, out)


@njit(cache=True)
def white_noise_std(sigma_uwb, std):
    """σ = hypot(σ_uwb, std) m of a range's white noise as the compiled kernels compute it (libm's
    hypot: Python's math.hypot can differ from it in the last bit), for the Python periods of a
    TDOA flight to give the compiled ones' numbers."""
    return math.hypot(sigma_uwb, std)


@njit(cache=True)
def tdoa_pair(ranging, slot, n_anchors, u):
    """(B, A) of a TDOA measurement among n_anchors anchors: TDoA2 (``RANGING_TDOA2``) the
    schedule's slot k → (k + 1 mod n, k), consecutive anchors; TDoA3 the uniform draw u in
    [0, 1) → one of the n (n − 1) ordered pairs with B ≠ A, each with probability 1/(n (n − 1))
    (j = ⌊u n (n − 1)⌋, B = j div (n − 1), A the (j mod (n − 1))-th anchor other than B)."""
    if ranging == RANGING_TDOA2:
        return (slot + 1) % n_anchors, slot
    m = n_anchors * (n_anchors - 1)
    j = min(int(u * m), m - 1)
    b = j // (n_anchors - 1)
    r = j % (n_anchors - 1)
    if r >= b:
        r += 1
    return b, r


@njit(cache=True, inline="always")
def track_true_eta(path, half, state, pos, track):
    """The true η of the tag at pos (3,) m near the last one (±0.5 m: half samples each side of
    it on the ``PathTables`` path), its unwrapped value and the true laps, in the world's state
    (``WorldState``, as ``World.step`` tracks them, without the environment changes); track
    (7,) scratch."""
    f, i = state.f, state.i
    L = path.length
    closest_local_one(path.padded_points, path.padded_sq, path.table, path.pad, half, path.step, L,
                      pos[0], pos[1], pos[2], f[4], track)
    f[5] += (track[0] - f[4] + 0.5 * L) % L - 0.5 * L
    f[4] = track[0]
    i[3] = max(i[3], int(math.floor(f[5] / L)))


@njit(cache=True, inline="always")
def range_measurement(tables, state, x, normals, field, uwb, uwb_rng, a, out):
    """The range of anchor a for the tag at out.pos (3,) m, on the world's ``WorldTables``,
    ``WorldState``, the vehicle's state x (14,) and the thesis's normals: its white normal
    (drawn for a lost range too), the loss chain, the bias field's terms (``FieldTables``
    field), σ = hypot(σ_uwb, std) of the white noise, the realistic UWB error (``UwbModel``
    uwb); into out.f[2:8] (nothing due where lost)."""
    f, i = state.f, state.i
    pos, o, parts, rot = out.pos, out.f, out.parts, out.rot
    white = 0.0
    if tables.noise:
        k = i[2]
        i[2] = k + 1
        white = normals[k]
    if range_lost(tables, uwb, uwb_rng):
        return
    true_range, err, los = anchor_range_error(tables, f[4], x, field, uwb, uwb_rng, a, white, pos, parts, rot)
    o[2] = 1.0
    o[3] = a
    o[4] = true_range + err
    o[5] = 1.0 if los else 0.0
    o[6] = err
    o[7] = -1.0


@njit(cache=True, inline="always")
def range_lost(tables, uwb, uwb_rng):
    """One step of the realistic model's loss chain (``UwbErrors.dropped``) where it is on: whether
    this range (or range difference) is lost; the chain's state advanced in ``uwb``."""
    if tables.uwb_on and uwb.noise and uwb.loss[0] > 0:
        losing, loss = uwb.losing, uwb.loss
        dropped = loss_step(uwb_rng, losing[0], loss[0], loss[1])
        losing[0] = dropped
        return dropped
    return False


@njit(cache=True, inline="always")
def anchor_range_error(tables, eta, x, field, uwb, uwb_rng, a, white, pos, parts, rot):
    """(‖p − p_a‖ m, its error m, line of sight) of a two-way range of anchor a for the tag at
    pos (3,) m, true η m, with its white normal: the bias field's terms, σ = hypot(σ_uwb, std)
    times white, the realistic UWB error (as ``range_measurement``, the loss chain aside);
    parts (B,), rot (3, 3) scratch."""
    bias, std, los = range_terms(field, a, pos, eta, parts)
    anchors = tables.anchors
    dx, dy, dz = anchors[a, 0] - x[0], anchors[a, 1] - x[1], anchors[a, 2] - x[2]
    distance = math.sqrt(dx * dx + dy * dy + dz * dz)
    err = bias
    if tables.noise:
        err += math.hypot(tables.uwb_noise, std) * white
    if tables.uwb_on:
        if tables.orientation:
            quaternion_matrix_into(x[6], x[7], x[8], x[9], rot)
        err += realistic_range_error(uwb_rng, uwb, a, pos, rot, parts, field.has_random)
    return distance, err, los


@njit(cache=True, inline="always")
def range_difference(tables, state, x, normals, field, uwb, uwb_rng, b, r, out):
    """The TDOA range difference of anchor b less reference anchor r for the tag at out.pos
    (3,) m: the white normals of b then r (drawn for a lost one too), the loss chain (one step
    per measurement), then each anchor's error e as a two-way range's (``anchor_range_error``,
    b first); z = (‖p − p_b‖ − ‖p − p_r‖) + (e_b − e_r), in line of sight where both are; into
    out.f[2:8] (nothing due where lost)."""
    f, i = state.f, state.i
    pos, o, parts, rot = out.pos, out.f, out.parts, out.rot
    white_b = 0.0
    white_r = 0.0
    if tables.noise:
        k = i[2]
        i[2] = k + 2
        white_b = normals[k]
        white_r = normals[k + 1]
    if range_lost(tables, uwb, uwb_rng):
        return
    eta = f[4]
    d_b, e_b, los_b = anchor_range_error(tables, eta, x, field, uwb, uwb_rng, b, white_b, pos, parts, rot)
    d_r, e_r, los_r = anchor_range_error(tables, eta, x, field, uwb, uwb_rng, r, white_r, pos, parts, rot)
    o[2] = 1.0
    o[3] = b
    o[4] = (d_b - d_r) + (e_b - e_r)
    o[5] = 1.0 if (los_b and los_r) else 0.0
    o[6] = e_b - e_r
    o[7] = r


@dataclass
class RangeMeasurement:
    """One UWB range: time s, anchor index, range m, and the simulator's truth: whether the
    anchor–tag segment was in line of sight, and the range error z − ‖p_a − p‖ (m). reference:
    for a TDOA range difference (range = ‖p − p_anchor‖ − ‖p − p_reference‖, error its error) the
    anchor whose distance it subtracts, −1 for a two-way range."""

    time: float
    anchor: int
    range: float
    los: bool
    error: float
    reference: int = -1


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
        #: how the tag measures (``RANGING_CODES`` of ``sensors.uwb_mode``)
        self.ranging = RANGING_CODES[s.uwb_mode]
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
        # the UWB model's generator, which also draws TDoA3's pairs (its own where the model is off)
        self._uwb_rng = (self.uwb_errors.rng if self.uwb_errors is not None
                         else np.random.default_rng([seed, 1]) if self.ranging == RANGING_TDOA3 else None)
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

    # ----------------------------------------------------------------- compiled periods
    @property
    def changes_pending(self) -> bool:
        """Whether environment changes are still to come (the compiled periods do not apply them)."""
        return bool(self._changes)

    def compiled_tables(self) -> WorldTables:
        """The world's constants as ``world_period`` takes them (``WorldTables``)."""
        s = self.scenario.sensors
        return WorldTables(self.control_period, self._baro_period, self._uwb_period, self._baro_walk,
                           float(s.baro_noise), float(s.uwb_noise), float(self._acc_std), float(self._gyr_std),
                           self.imu_per_step, self.scenario.n_anchors, self.path.half_window(0.5), self.noise,
                           self._orientation, self.bias_field.mode != "field", self.uwb_errors is not None,
                           self.imu_errors is not None, self.ranging, self._imu_dt,
                           np.ascontiguousarray(self.scenario.anchor_positions, dtype=np.float64))

    def state_arrays(self) -> WorldState:
        """A copy of the world's own state (``WorldState``); ``load_state_arrays`` takes it back."""
        return WorldState(np.array([self.time, self._next_baro, self._next_uwb, self.baro_offset, self._eta,
                                    self._eta_unwrapped]),
                          np.array([self._step_index, self._next_anchor, self._buffer_next, self.true_laps],
                                   dtype=np.int64))

    def load_state_arrays(self, state: WorldState) -> None:
        """Take back the state of ``state_arrays`` after the compiled periods."""
        f, i = state.f.tolist(), state.i.tolist()
        self.time, self._next_baro, self._next_uwb, self.baro_offset, self._eta, self._eta_unwrapped = f
        self._step_index, self._next_anchor, self._buffer_next, self.true_laps = i

    @property
    def normals_per_period(self) -> int:
        """The most normals of the thesis's stream one period takes: 6 per IMU sample, 2 for the
        barometer, 1 for a two-way range or 2 for a range difference."""
        return 6 * self.imu_per_step + 2 + (1 if self.ranging == RANGING_TWR else 2)

    def normals_ahead(self, k: int) -> np.ndarray:
        """The buffer of the thesis's normals with at least k of them after the next one (the
        same stream, whatever the blocks it is drawn in: see ``_normals``)."""
        if self._buffer.shape[0] - self._buffer_next < k:
            self._normals(k)
            self._buffer_next -= k  # _normals took them: give them back, the kernels take them
        return self._buffer

    def compiled_arrays(self, tables: WorldTables, normals_ahead: int) -> tuple:
        """(``WorldArrays``, UWB model's generator, IMU model's generator) for ``world_period``,
        the state a copy (``load_compiled_arrays`` takes it back), with at least normals_ahead
        of the thesis's normals in the buffer (where the noise is on)."""
        buffer = self.normals_ahead(normals_ahead) if self.noise else self._buffer
        uwb, imu = self.uwb_errors, self.imu_errors
        arrays = WorldArrays(tables, self.state_arrays(), self.vehicle.state_arrays(), self.vehicle.compiled_tables(),
                             buffer, self.bias_field.compiled_tables(),
                             uwb.state_arrays() if uwb is not None else NO_UWB_MODEL,
                             imu.state_arrays() if imu is not None else NO_IMU_MODEL, self.path.compiled_tables())
        uwb_rng = self._uwb_rng if self._uwb_rng is not None else NO_RNG
        return arrays, uwb_rng, (imu.rng if imu is not None else NO_RNG)

    def load_compiled_arrays(self, arrays: WorldArrays) -> None:
        """Take back the state of ``compiled_arrays`` after the compiled periods."""
        self.load_state_arrays(arrays.state)
        self.vehicle.load_state_arrays(arrays.vehicle)
        if self.imu_errors is not None:
            self.imu_errors.load_state_arrays(arrays.imu)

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
        state = self.vehicle.state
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
            if self.ranging != RANGING_TWR:
                return Measurements(imu_time, accel, gyro, baro, self._range_difference(t, a, p))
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

    def _range_difference(self, t: float, slot: int, p) -> RangeMeasurement | None:
        """The TDOA measurement at time t s of the schedule's slot for the tag at p (3,) m
        (``range_difference``, in the same order of draws); None where lost."""
        u = self._uwb_rng.random() if self.ranging == RANGING_TDOA3 else 0.0
        b, r = tdoa_pair(self.ranging, slot, self.scenario.n_anchors, u)
        white_b = white_r = 0.0
        if self.noise:  # drawn for a lost measurement too
            i = self._normals(2)
            white_b, white_r = float(self._buffer[i]), float(self._buffer[i + 1])
        errors = self.uwb_errors
        if errors is not None and errors.dropped():
            return None
        d_b, e_b, los_b = self._anchor_range_error(b, p, white_b)
        d_r, e_r, los_r = self._anchor_range_error(r, p, white_r)
        return RangeMeasurement(t, int(b), (d_b - d_r) + (e_b - e_r), bool(los_b and los_r), e_b - e_r, int(r))

    def _anchor_range_error(self, a: int, p, white: float):
        """(‖p − p_a‖ m, the error m a two-way range of anchor a would have, line of sight) for
        the tag at p (3,) m with its white normal (``anchor_range_error``)."""
        bias, std, rnd, los = self.bias_field.terms(a, p, self._eta)
        ax, ay, az = self._anchor_rows[a]
        dx, dy, dz = ax - float(p[0]), ay - float(p[1]), az - float(p[2])
        distance = math.sqrt(dx * dx + dy * dy + dz * dz)
        err = bias
        if self.noise:
            err += white_noise_std(self.scenario.sensors.uwb_noise, std) * white
        if self.uwb_errors is not None:
            err += self.uwb_errors.error(a, p, self.vehicle.R if self._orientation else None, rnd)
        return distance, err, los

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
