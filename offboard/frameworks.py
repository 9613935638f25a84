"""Offboard frameworks: how one lap's log becomes the range-error set B(j) (2-5).

Each pipeline maps (session, log) → ``RangeErrors``: for every range k its anchor, path variable
η_k (2-3)/(2-4) and error e_k = z_k − ‖p_a − p(t_k)‖ (2-2), plus the barometer offset estimate
and diagnostics. The session feeds the errors to the RLS filter (``offboard.rls``).

* ``mc`` — the thesis's motion-capture best case: p(t_k) is the log's ground truth.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["RangeErrors", "LapRejected", "PIPELINES", "positions_at", "range_errors"]


class LapRejected(ValueError):
    """The lap cannot be used (the reason says why); the previous θ is kept."""


@dataclass
class RangeErrors:
    """B(j): anchor (M,) int, eta (M,) m, error (M,) m; baro_offset m; diagnostics; timings s."""

    anchor: np.ndarray
    eta: np.ndarray
    error: np.ndarray
    baro_offset: float
    diagnostics: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)


def positions_at(times, sample_times, positions) -> np.ndarray:
    """Positions (M, 3) at ``times`` (M,) by linear interpolation of a trajectory sampled at
    ``sample_times`` (S,) (increasing) with ``positions`` (S, 3)."""
    return np.column_stack([np.interp(times, sample_times, positions[:, i]) for i in range(3)])


def range_errors(anchors, anchor_index, ranges, positions) -> np.ndarray:
    """(2-2): e_k = z_k − ‖p_{a_k} − p_k‖ for ranges (M,), anchor_index (M,), positions (M, 3)."""
    d = anchors[anchor_index] - positions
    return ranges - np.sqrt((d * d).sum(1))


def mc_pipeline(session, log) -> RangeErrors:
    """Range errors from the ground truth in the log (the thesis's motion-capture experiment)."""
    if "true_position" not in log:
        raise LapRejected("framework mc needs ground truth (true_position) in the iteration log")
    p = positions_at(log["range_time"], log["est_time"], log["true_position"])
    e = range_errors(session.anchors, log["range_anchor"], log["range"], p)
    eta = session.path.closest(p).eta
    # barometer offset from the truth: mean of altitude − true height over the lap
    if log["baro_time"].size:
        z_true = np.interp(log["baro_time"], log["est_time"], log["true_position"][:, 2])
        baro_offset = float(np.mean(log["baro_altitude"] - z_true))
    else:
        baro_offset = session.baro_offset
    return RangeErrors(log["range_anchor"], eta, e, baro_offset)


PIPELINES = {"mc": mc_pipeline}
