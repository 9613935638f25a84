"""Sensor sources: where the vehicle runner's measurements come from.

The contract (docs/architecture.md, "Connecting a real vehicle"): a source has one method,

    next_step(command) -> SensorStep | None

called once per estimator period. ``command`` is the runner's last ``ControlCommand`` (None
before the first step): a closed-loop source hands it to the vehicle (the simulator's plant, or a
real flight controller's inner loop) and returns the samples of the period that follows; an
open-loop source (a recording) ignores it. ``None`` ends the flight. Times are the vehicle's
clock in seconds, increasing.

* ``SensorStep`` — one period's samples: IMU (all samples of the period), barometer and UWB
  samples (zero or more each), optional ground truth at the period's end;
* ``RecordedSource`` — a recorded flight (the on-disk lap logs, ``uwb_ibe.protocol.logfiles``) cut back
  into estimator periods at its ``est_time`` stamps: replaying a flight's recorded sensors through
  the runner with the same estimator reproduces its onboard estimates;
* ``RecordedLink`` — stands in for the offboard link with the ``bias_update`` messages a recorded
  flight applied (``update_NNNN.msgpack``), so a learning flight replays with the same θ.

The simulator's source lives with the wiring (``uwb_ibe.sim_source``): this package never
imports ``sim``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from uwb_ibe.protocol.ranging import reference_or_twr
from uwb_ibe.protocol.logfiles import HELLO_FILE, WELCOME_FILE, lap_files, read_message, update_file

__all__ = ["SensorSource", "SensorStep", "RecordedSource", "RecordedLink", "read_recorded_flight"]


@dataclass(slots=True)
class SensorStep:
    """The samples of one estimator period ending at ``time`` (s).

    imu_time (n,) s, accel (n, 3) m/s² specific force in the body frame, gyro (n, 3) rad/s body
    rates — n ≥ 0 (with none the runner holds the last IMU reading). baro: list of
    (time s, altitude m) as measured (the runner subtracts the barometer offset). ranges: list of
    (time s, anchor index, range m, line of sight or None, reference anchor): the reference is the
    anchor whose distance a TDOA range difference subtracts, ``uwb_ibe.protocol.ranging.TWR`` (−1)
    for a two-way range, and a 4-tuple is a two-way range. dt: the period's length, s (None: the
    runner's nominal period). truth: None, or (position (3,) m, velocity (3,) m/s, quaternion (4,)
    (w, x, y, z), R (3, 3) or None) at ``time``, from the simulator or motion capture.
    """

    time: float
    imu_time: np.ndarray
    accel: np.ndarray
    gyro: np.ndarray
    baro: list = field(default_factory=list)
    ranges: list = field(default_factory=list)
    dt: float | None = None
    truth: tuple | None = None


@runtime_checkable
class SensorSource(Protocol):
    """What the vehicle runner reads (the module doc's contract): the simulator
    (``uwb_ibe.sim_source.SimulatorSource``), a recording (``RecordedSource``) or a real
    vehicle's drivers. ``initial_position`` is optional: the runner starts the estimate at the
    source's (3,) m position where it has one."""

    def next_step(self, command) -> SensorStep | None:
        """The samples of the next estimator period after ``command`` (a ControlCommand, None
        before the first); None ends the flight."""


def read_recorded_flight(directory) -> tuple:
    """(hello body, [iteration_log bodies in lap order]) of a recorded flight's directory;
    ValueError naming the file on any problem."""
    directory = Path(directory)
    files = lap_files(directory)
    if not files:
        raise ValueError(f"{directory}: no lap_NNNN.msgpack files")
    numbers = [int(f.name[4:-8]) for f in files]
    missing = sorted(set(range(1, numbers[-1] + 1)) - set(numbers))
    if missing:
        raise ValueError(f"{directory}: lap_{missing[0]:04d}.msgpack is missing (laps {numbers[0]}–{numbers[-1]} are "
                         f"there but {len(missing)} of them not): a recording holds every lap from 1 on")
    hello = read_message(directory / HELLO_FILE, "hello")["body"]
    laps = [read_message(f, "iteration_log")["body"] for f in files]
    for n, f, lap in zip(numbers, files, laps):
        if int(lap["iteration"]) != n:
            raise ValueError(f"{f}: holds lap {lap['iteration']}, its name says lap {n}")
    return hello, laps


class RecordedSource:
    """Open-loop source over recorded laps (iteration_log bodies, in order).

    Period k ends at the recording's k-th ``est_time`` stamp t_k and carries every sample with
    t_{k−1} < time ≤ t_k (+ ``tolerance_s``, for stamps computed in floating point); its ``dt`` is
    t_k − t_{k−1} (the first period: the median period). Truth is passed on where the logs have it.
    """

    def __init__(self, laps, tolerance_s: float = 1e-9):
        laps = list(laps)
        if not laps:
            raise ValueError("a recorded flight needs at least one lap")

        def cat(key, shape=()):
            parts = [np.asarray(lap[key], dtype=np.float64).reshape((-1,) + shape) for lap in laps]
            return np.concatenate(parts)

        self.est_time = cat("est_time")
        if self.est_time.size == 0 or np.any(np.diff(self.est_time) <= 0):
            raise ValueError("recorded est_time must be non-empty and strictly increasing across the laps")
        self.imu_time, self.accel, self.gyro = cat("imu_time"), cat("accel", (3,)), cat("gyro", (3,))
        self.baro_time, self.baro_altitude = cat("baro_time"), cat("baro_altitude")
        self.range_time, self.range = cat("range_time"), cat("range")
        self.range_anchor = np.concatenate([np.asarray(lap["range_anchor"]) for lap in laps]).astype(np.int64)
        self.range_reference = np.concatenate([reference_or_twr(lap) for lap in laps]).astype(np.int64)
        self.range_los = (np.concatenate([np.asarray(lap["range_los"]) for lap in laps])
                          if all("range_los" in lap for lap in laps) else None)
        have_truth = all("true_position" in lap and "true_velocity" in lap and "true_quaternion" in lap for lap in laps)
        self.truth = ((cat("true_position", (3,)), cat("true_velocity", (3,)), cat("true_quaternion", (4,)))
                      if have_truth else None)
        for name in ("imu_time", "baro_time", "range_time"):
            t = getattr(self, name)
            if np.any(np.diff(t) < 0):
                order = np.argsort(t, kind="stable")  # samples out of order: sort them, keep their rows together
                self._reorder(name, order)
        ends = self.est_time + tolerance_s
        # index of the first sample of each period's successor: samples [cut[k-1], cut[k]) belong to period k
        self._imu_cut = np.searchsorted(self.imu_time, ends, side="right")
        self._baro_cut = np.searchsorted(self.baro_time, ends, side="right")
        self._range_cut = np.searchsorted(self.range_time, ends, side="right")
        self.nominal_period = float(np.median(np.diff(self.est_time))) if self.est_time.size > 1 else 0.005
        self._k = 0

    def _reorder(self, name: str, order) -> None:
        groups = {"imu_time": ("imu_time", "accel", "gyro"), "baro_time": ("baro_time", "baro_altitude"),
                  "range_time": ("range_time", "range", "range_anchor", "range_reference")}[name]
        for attr in groups:
            setattr(self, attr, getattr(self, attr)[order])
        if name == "range_time" and self.range_los is not None:
            self.range_los = self.range_los[order]

    @property
    def initial_position(self) -> np.ndarray:
        """The first recorded true position (3,) m, or None without truth: where the recorded
        vehicle started (its estimator's first estimate is one period later)."""
        return None if self.truth is None else self.truth[0][0].copy()

    def next_step(self, command=None) -> SensorStep | None:
        k = self._k
        if k >= self.est_time.size:
            return None
        self._k = k + 1
        i0, i1 = (self._imu_cut[k - 1] if k else 0), self._imu_cut[k]
        b0, b1 = (self._baro_cut[k - 1] if k else 0), self._baro_cut[k]
        r0, r1 = (self._range_cut[k - 1] if k else 0), self._range_cut[k]
        los = self.range_los
        ref = self.range_reference
        ranges = [(float(self.range_time[i]), int(self.range_anchor[i]), float(self.range[i]),
                   None if los is None else bool(los[i])) + ((int(ref[i]),) if ref[i] >= 0 else ())
                  for i in range(r0, r1)]
        baro = [(float(self.baro_time[i]), float(self.baro_altitude[i])) for i in range(b0, b1)]
        t = float(self.est_time[k])
        dt = t - float(self.est_time[k - 1]) if k else self.nominal_period
        truth = None
        if self.truth is not None:
            truth = (self.truth[0][k], self.truth[1][k], self.truth[2][k], None)
        return SensorStep(t, self.imu_time[i0:i1], self.accel[i0:i1], self.gyro[i0:i1], baro, ranges, dt, truth)


class RecordedLink:
    """A link stand-in that answers each lap's end with the ``bias_update`` a recorded flight
    applied after that lap (``update_NNNN.msgpack`` in ``directory``; None where there is none),
    and ``connect`` with its ``welcome.msgpack`` (None if absent). Lockstep only."""

    mode = "lockstep"

    def __init__(self, directory):
        self.directory = Path(directory)

    def connect(self):
        f = self.directory / WELCOME_FILE
        return read_message(f, "welcome")["body"] if f.exists() else None

    def end_of_lap(self, iteration: int, log: dict, baro_offset: float):
        f = update_file(self.directory, iteration)
        if not f.exists():
            return None
        body = read_message(f, "bias_update")["body"]
        if int(body["iteration"]) != int(iteration):
            raise ValueError(f"{f}: holds the update of lap {body['iteration']}, its name says lap {iteration}")
        return body

    def close(self):
        pass
