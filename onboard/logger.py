"""Per-lap (iteration) log: every measurement with its timestamp and anchor id, the onboard
estimates and, in simulation, the truth — what the offboard side needs (the iteration_log of protocol/README.md, 5.3).

``IterationLogger`` appends in the 200 Hz loop (plain list appends) and turns the lap into
arrays once, at the lap's end (``finish``).
"""
from __future__ import annotations

import numpy as np

from uwb_ibe.protocol.ranging import TWR
from uwb_ibe.protocol.rotation import quat_from_matrix

__all__ = ["IterationLogger"]

class IterationLogger:
    """Collects one lap. ``add_*`` in the loop, ``finish()`` → dict of arrays, then it is empty."""

    def __init__(self):
        self._clear()

    def _clear(self):
        self._imu_t, self._acc, self._gyr = [], [], []
        self._baro_t, self._baro = [], []
        self._rt, self._ra, self._r, self._rlos, self._rref = [], [], [], [], []
        self._et, self._ep, self._ev, self._eR, self._eeta = [], [], [], [], []
        self._tp, self._tv, self._tq = [], [], []

    def add_imu(self, times, accel, gyro):
        """times (n,) s, accel (n, 3), gyro (n, 3)."""
        self._imu_t.append(times)
        self._acc.append(accel)
        self._gyr.append(gyro)

    def add_baro(self, time, altitude):
        self._baro_t.append(time)
        self._baro.append(altitude)

    def add_range(self, time, anchor, value, los=None, reference=TWR):
        """One range (m) of anchor index ``anchor`` at time s; for a TDOA range difference
        ``reference`` is the anchor whose distance it subtracts (``uwb_ibe.protocol.ranging``)."""
        self._rt.append(time)
        self._ra.append(anchor)
        self._rref.append(reference)
        self._r.append(value)
        if los is not None:
            self._rlos.append(los)

    def add_estimate(self, time, p, v, R, eta):
        self._et.append(time)
        self._ep.append(p)
        self._ev.append(v)
        self._eR.append(R)
        self._eeta.append(eta)

    def add_truth(self, p, v, q):
        """True position, velocity, quaternion at the last estimate's time."""
        self._tp.append(p)
        self._tv.append(v)
        self._tq.append(q)

    def add_block(self, imu_time, accel, gyro, baro, ranges, range_anchor, estimates, truth, range_reference=None):
        """Many periods at once, as the ``add_*`` calls of each would add them: imu_time (n,) s,
        accel, gyro (n, 3); baro (m, 2) time s, altitude m; ranges (r, 3) time s, range m, line of
        sight (1/0) with range_anchor (r,); estimates (k, 17) time s, p (3), v (3), R (9, row
        major), η m; truth (k, 10) p, v, q — or None; range_reference (r,) the TDOA reference
        anchors (None: every range two-way)."""
        self.add_imu(imu_time, accel, gyro)
        self._baro_t.extend(baro[:, 0].tolist())
        self._baro.extend(baro[:, 1].tolist())
        self._rt.extend(ranges[:, 0].tolist())
        self._ra.extend(range_anchor.tolist())
        self._rref.extend(range_reference.tolist() if range_reference is not None else [TWR] * len(range_anchor))
        self._r.extend(ranges[:, 1].tolist())
        self._rlos.extend((ranges[:, 2] != 0.0).tolist())
        self._et.extend(estimates[:, 0].tolist())
        self._ep.extend(estimates[:, 1:4])
        self._ev.extend(estimates[:, 4:7])
        self._eR.extend(estimates[:, 7:16].reshape(-1, 3, 3))
        self._eeta.extend(estimates[:, 16].tolist())
        if truth is not None:
            self._tp.extend(truth[:, 0:3])
            self._tv.extend(truth[:, 3:6])
            self._tq.extend(truth[:, 6:10])

    def __len__(self):
        return len(self._et)

    def finish(self) -> dict:
        """The lap's arrays, named and shaped as the iteration_log fields of protocol/README.md
        (5.3; the schema in uwb_ibe.protocol.messages); the truth fields only if truth was added."""
        d = {
            "imu_time": np.concatenate(self._imu_t) if self._imu_t else np.zeros(0),
            "accel": np.concatenate(self._acc) if self._acc else np.zeros((0, 3)),
            "gyro": np.concatenate(self._gyr) if self._gyr else np.zeros((0, 3)),
            "baro_time": np.array(self._baro_t, dtype=np.float64),
            "baro_altitude": np.array(self._baro, dtype=np.float64),
            "range_time": np.array(self._rt, dtype=np.float64),
            "range_anchor": np.array(self._ra, dtype=np.int32),
            "range": np.array(self._r, dtype=np.float64),
            "est_time": np.array(self._et, dtype=np.float64),
            "est_position": np.array(self._ep, dtype=np.float64).reshape(-1, 3),
            "est_velocity": np.array(self._ev, dtype=np.float64).reshape(-1, 3),
            "est_quaternion": quat_from_matrix(np.array(self._eR).reshape(-1, 3, 3)),
            "est_eta": np.array(self._eeta, dtype=np.float64),
        }
        if any(r != TWR for r in self._rref):  # a TDOA lap; a TWR lap's log has no such field
            d["range_reference"] = np.array(self._rref, dtype=np.int32)
        if self._tp:
            d["true_position"] = np.array(self._tp, dtype=np.float64)
            d["true_velocity"] = np.array(self._tv, dtype=np.float64)
            d["true_quaternion"] = np.array(self._tq, dtype=np.float64)
        if self._rlos and len(self._rlos) == len(self._rt):
            d["range_los"] = np.array(self._rlos, dtype=bool)
        self._clear()
        return d
