"""Non-line-of-sight (NLOS) geometry: how much of an anchor-tag segment runs through obstacles.

Obstacles are axis-aligned boxes ``lower[b] <= x <= upper[b]`` (metres, world frame). The range
bias of a UWB measurement is modelled as proportional to the length of the straight anchor-tag
segment inside each box (``bias_per_m[b]`` metres of bias per metre crossed), and so is the extra
NLOS noise standard deviation (``noise_per_m[b]``). This is the ``field`` bias mode of a scenario
(sim/README.md): the bias varies along and across the path.

Everything here is vectorised over segments (M) and boxes (B) with no Python loops, so a single
measurement (M = 1) costs a handful of numpy calls: it runs at 200 Hz inside the simulation loop.
All arrays are float64.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["segment_length_in_boxes", "segment_lengths_one", "field_bias_and_std_one", "nlos_bias_and_std", "line_of_sight", "LOS_TOLERANCE"]

#: Obstructed length (m) below which a segment counts as line of sight.
LOS_TOLERANCE = 1e-9

#: Direction components (m) at or below this magnitude count as parallel to the slab.
_PARALLEL = 1e-100


def _as_points(x: np.ndarray | list, what: str) -> np.ndarray:
    """Return ``x`` as a float64 array of shape (M, 3) (a single point (3,) becomes (1, 3))."""
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{what} must have shape (M, 3) or (3,), got {a.shape}")
    return a


def _as_boxes(lower, upper) -> tuple[np.ndarray, np.ndarray]:
    """Return ``lower, upper`` as float64 arrays of shape (B, 3) (B may be 0)."""
    lo = np.asarray(lower, dtype=np.float64).reshape(-1, 3)
    hi = np.asarray(upper, dtype=np.float64).reshape(-1, 3)
    if lo.shape != hi.shape:
        raise ValueError(f"lower and upper must have the same shape (B, 3), got {lo.shape} and {hi.shape}")
    return lo, hi


def segment_length_in_boxes(start, end, lower, upper) -> np.ndarray:
    """Length (m) of each segment ``start[m] -> end[m]`` inside each axis-aligned box ``b``.

    Slab method: on every axis the segment's parameter interval inside the slab
    ``lower[b, k] <= x_k <= upper[b, k]`` is intersected over the three axes and with [0, 1].
    A segment parallel to a slab (zero direction component on that axis) is inside the slab for
    all parameters or for none, depending on its coordinate; a zero-length segment has length 0.
    Neither case produces warnings or NaN.

    Args:
        start: (M, 3) or (3,) segment start points, metres.
        end: (M, 3) or (3,) segment end points, metres; broadcast against ``start``.
        lower: (B, 3) box minimum corners, metres (B may be 0).
        upper: (B, 3) box maximum corners, metres, ``upper >= lower``.

    Returns:
        (M, B) float64 array of lengths inside each box, metres, ``0 <= L <= |end - start|``.
        M is 1 when both ``start`` and ``end`` are single points.
    """
    s = _as_points(start, "start")
    e = _as_points(end, "end")
    lo, hi = _as_boxes(lower, upper)
    d = e - s                                       # (M, 3) direction, metres
    length = np.sqrt(np.add.reduce(d * d, axis=1))  # (M,)
    # An axis with (almost) zero direction is parallel to its slabs. Dividing by a tiny positive
    # step instead of d turns "inside the slab" into an interval far wider than [0, 1] and
    # "outside" into an interval entirely beyond it, without inf, NaN or warnings.
    inv = 1.0 / np.where(np.abs(d) <= _PARALLEL, _PARALLEL, d)[:, None, :]   # (M, 1, 3)
    s3 = s[:, None, :]                              # (M or 1, 1, 3)
    t1 = (lo - s3) * inv                            # (M, B, 3) parameters of the slab planes
    t2 = (hi - s3) * inv
    # (M, B) entry and exit parameters, clipped to the segment's [0, 1] (ufunc.reduce directly:
    # the ndarray.max wrapper costs more than the reduction itself at M = 1).
    t_in = np.maximum.reduce(np.minimum(t1, t2), axis=2, initial=0.0)
    t_out = np.minimum.reduce(np.maximum(t1, t2), axis=2, initial=1.0)
    return np.maximum(t_out - t_in, 0.0) * length[:, None]


@njit(cache=True)
def segment_lengths_one(start, end, lower, upper, out):
    """``segment_length_in_boxes`` of ONE segment start (3,) → end (3,) m through boxes
    lower/upper (B, 3) m, into out (B,) m: the same slab method on scalars (compiled: it runs at
    the UWB rate inside the simulation loop)."""
    d0, d1, d2 = end[0] - start[0], end[1] - start[1], end[2] - start[2]
    length = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    d = (d0, d1, d2)
    for b in range(lower.shape[0]):
        t_in, t_out = 0.0, 1.0
        for k in range(3):
            dk = d[k]
            inv = 1.0 / (_PARALLEL if abs(dk) <= _PARALLEL else dk)
            t1 = (lower[b, k] - start[k]) * inv
            t2 = (upper[b, k] - start[k]) * inv
            t_in = max(t_in, min(t1, t2))
            t_out = min(t_out, max(t1, t2))
        out[b] = max(t_out - t_in, 0.0) * length


@njit(cache=True)
def field_bias_and_std_one(start, end, lower, upper, bias_per_m, noise_per_m):
    """``nlos_bias_and_std`` of ONE segment start (3,) → end (3,) m: (bias m, std m), the
    lengths of ``segment_lengths_one`` weighted by bias_per_m and noise_per_m (B,)."""
    L = np.empty(lower.shape[0])
    segment_lengths_one(start, end, lower, upper, L)
    bias = 0.0
    std = 0.0
    for b in range(L.shape[0]):
        bias += L[b] * bias_per_m[b]
        std += L[b] * noise_per_m[b]
    return bias, std


def nlos_bias_and_std(anchor_positions, tag_positions, lower, upper, bias_per_m, noise_per_m) -> tuple:
    """Range bias and extra NLOS noise standard deviation of anchor-tag measurements.

    Args:
        anchor_positions: (M, 3) or (3,) anchor positions, metres.
        tag_positions: (M, 3) or (3,) tag positions, metres (broadcast against the anchors).
        lower: (B, 3) box minimum corners, metres (B may be 0).
        upper: (B, 3) box maximum corners, metres.
        bias_per_m: (B,) metres of range bias per metre of segment inside box b (>= 0).
        noise_per_m: (B,) metres of extra noise std per metre of segment inside box b (>= 0).

    Returns:
        ``(bias, std)``: two (M,) float64 arrays, metres, ``bias = sum_b bias_per_m[b] * L[m, b]``
        and ``std = sum_b noise_per_m[b] * L[m, b]``. Both are zero in line of sight and when B = 0.
    """
    L = segment_length_in_boxes(anchor_positions, tag_positions, lower, upper)  # (M, B)
    kb = np.asarray(bias_per_m, dtype=np.float64).reshape(-1)
    kn = np.asarray(noise_per_m, dtype=np.float64).reshape(-1)
    if kb.shape[0] != L.shape[1] or kn.shape[0] != L.shape[1]:
        raise ValueError(
            f"bias_per_m and noise_per_m must have shape ({L.shape[1]},), got {kb.shape} and {kn.shape}"
        )
    return L @ kb, L @ kn


def line_of_sight(anchor_positions, tag_positions, lower, upper) -> np.ndarray:
    """Whether each anchor-tag segment crosses no box.

    Args:
        anchor_positions: (M, 3) or (3,) anchor positions, metres.
        tag_positions: (M, 3) or (3,) tag positions, metres.
        lower: (B, 3) box minimum corners, metres (B may be 0).
        upper: (B, 3) box maximum corners, metres.

    Returns:
        (M,) bool array, True where the length inside every box is below ``LOS_TOLERANCE``
        (1e-9 m); all True when B = 0.
    """
    L = segment_length_in_boxes(anchor_positions, tag_positions, lower, upper)
    return np.all(L < LOS_TOLERANCE, axis=1)
