"""The two ways a UWB tag measures distance, and the model both processes share.

* **TWR** (two-way ranging): a range to one anchor, z = ‖p − p_B‖ + b_B(η) + ν (2-2).
* **TDOA** (time difference of arrival; Loco Positioning TDoA2/TDoA3): the tag only listens and
  measures the difference of its distances to two anchors,
  z = ‖p − p_B‖ − ‖p − p_A‖ + b_B(η) − b_A(η) + ν, with B the range's ``range_anchor`` and A its
  ``range_reference``.

One measurement row carries both indices; ``range_reference`` is ``TWR`` (−1) for a two-way
range, so one array of rows may hold either kind and a TWR log is the case with every reference
−1. The bias of a difference is the difference of the anchors' biases, and, the anchors'
profiles independent, its variance the sum σ²_B(η) + σ²_A(η). A bias profile common to every
anchor cancels in every difference: in TDOA it is unobservable, and the learned θ is defined up
to that common part (``zero_mean_gauge`` fixes it).
"""
from __future__ import annotations

import numpy as np

__all__ = ["TWR", "RANGING_MODES", "is_tdoa", "reference_or_twr", "model_distance", "model_gradient",
           "difference_rows", "zero_mean_gauge", "within_baseline", "BASELINE_MARGIN_M"]

#: m: how far beyond its anchors' baseline a TDOA range difference may lie (noise and bias)
BASELINE_MARGIN_M = 1.0

#: the ``range_reference`` of a two-way range (no second anchor)
TWR = -1

#: the hello's ``ranging`` values
RANGING_MODES = ("twr", "tdoa")


def reference_or_twr(log: dict) -> np.ndarray:
    """(Nr,) int: the log's ``range_reference``, or every range TWR where the field is absent."""
    ref = log.get("range_reference")
    if ref is None:
        return np.full(np.asarray(log["range_anchor"]).shape, TWR, dtype=np.int64)
    return np.asarray(ref, dtype=np.int64)


def is_tdoa(reference) -> np.ndarray:
    """(Nr,) bool: the rows that are range differences (``reference`` ≥ 0)."""
    return np.asarray(reference) >= 0


def model_distance(anchors, anchor, reference, position) -> np.ndarray:
    """The bias-free measurement model h(p): ‖p − p_B‖ for a TWR row, ‖p − p_B‖ − ‖p − p_A‖ for a
    TDOA row. anchors (A, 3) m, anchor (M,) B, reference (M,) A or TWR, position (M, 3) m → (M,) m."""
    anchors = np.asarray(anchors, dtype=np.float64)
    position = np.asarray(position, dtype=np.float64)
    anchor = np.asarray(anchor, dtype=np.int64)
    reference = np.asarray(reference, dtype=np.int64)
    d = np.linalg.norm(position - anchors[anchor], axis=-1)
    tdoa = reference >= 0
    if np.any(tdoa):
        d = d - np.where(tdoa, np.linalg.norm(position - anchors[np.where(tdoa, reference, 0)], axis=-1), 0.0)
    return d


def model_gradient(anchors, anchor, reference, position) -> np.ndarray:
    """∂h/∂p (M, 3) of ``model_distance``: the unit vector from B to p, less the one from A for a
    TDOA row (zero where p sits on an anchor)."""
    anchors = np.asarray(anchors, dtype=np.float64)
    position = np.asarray(position, dtype=np.float64)

    def unit(a):
        d = position - anchors[a]
        n = np.linalg.norm(d, axis=-1, keepdims=True)
        return np.divide(d, n, out=np.zeros_like(d), where=n > 0)

    reference = np.asarray(reference, dtype=np.int64)
    g = unit(np.asarray(anchor, dtype=np.int64))
    tdoa = reference >= 0
    if np.any(tdoa):
        g = g - np.where(tdoa[:, None], unit(np.where(tdoa, reference, 0)), 0.0)
    return g


def difference_rows(regressors, anchor, reference, n_anchors: int, reference_sign: float = -1.0) -> np.ndarray:
    """The regressor rows of a measurement's bias over all anchors' stacked coefficients:
    (M, A·N_b), row k = h(η_k)ᵀ in anchor B's block, minus h(η_k)ᵀ in anchor A's for a TDOA row,
    so that row · vec(θ) = b_B(η_k) − b_A(η_k). regressors (M, N_b) = h(η_k)ᵀ. reference_sign
    +1: the rows of σ²_B + σ²_A, the variance of a difference of independent biases."""
    H = np.asarray(regressors, dtype=np.float64)
    m, nb = H.shape
    rows = np.zeros((m, n_anchors * nb))
    k = np.arange(m)[:, None]
    cols = np.arange(nb)[None, :]
    anchor = np.asarray(anchor, dtype=np.int64)
    reference = np.asarray(reference, dtype=np.int64)
    rows[k, anchor[:, None] * nb + cols] += H
    tdoa = reference >= 0
    if np.any(tdoa):
        kt = np.flatnonzero(tdoa)[:, None]
        rows[kt, reference[tdoa][:, None] * nb + cols] += reference_sign * H[tdoa]
    return rows


def zero_mean_gauge(theta) -> np.ndarray:
    """θ (A, N_b) less its mean over the anchors: the representative of TDOA's equivalence class
    {θ + 1 cᵀ} whose anchors' profiles sum to zero at every coefficient. Every difference
    b_B − b_A, and so everything the vehicle computes from θ, is the same for all members."""
    theta = np.asarray(theta, dtype=np.float64)
    return theta - theta.mean(axis=0, keepdims=True)


def within_baseline(anchors, anchor, reference, value, margin: float = BASELINE_MARGIN_M) -> np.ndarray:
    """(M,) bool: the rows that a tag anywhere could have measured. A TDOA range difference
    obeys |‖p − p_B‖ − ‖p − p_A‖| ≤ ‖p_B − p_A‖ (the triangle inequality) wherever p is; a row
    beyond its anchors' baseline by more than ``margin`` m is a decoding or clock error, not a
    measurement (a real receiver's outlier filter drops it). Two-way rows are always True.
    anchors (A, 3) m, anchor (M,), reference (M,) (TWR: −1), value (M,) m."""
    anchors = np.asarray(anchors, dtype=np.float64)
    reference = np.asarray(reference, dtype=np.int64)
    tdoa = reference >= 0
    baseline = np.linalg.norm(anchors[np.asarray(anchor, dtype=np.int64)] - anchors[np.where(tdoa, reference, 0)], axis=-1)
    return ~tdoa | (np.abs(np.asarray(value, dtype=np.float64)) <= baseline + margin)
