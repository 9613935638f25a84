"""Small rotation helpers and the frame conventions shared by every part (SO(3) exponential,
quaternions, gravity).

Conventions: the world frame has z up, gravity is g = (0, 0, −STANDARD_GRAVITY) m/s²; R maps
body to world coordinates; quaternions are (w, x, y, z), Hamilton, unit norm, q ≅ R. The
functions take float64 numpy arrays, ``quaternion_matrix_rows`` anything with arithmetic (floats,
numpy arrays, torch tensors).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["STANDARD_GRAVITY", "GRAVITY", "cross", "skew", "so3_exp", "quat_from_matrix", "matrix_from_quat",
           "quaternion_matrix_rows"]

STANDARD_GRAVITY = 9.81                        # m/s², |g|: every part of the system uses this value
GRAVITY = (0.0, 0.0, -STANDARD_GRAVITY)        # g in the world frame (z up), m/s²


def cross(a, b) -> np.ndarray:
    """a × b for (3,) vectors (written out: numpy's cross has a large per-call overhead for one pair)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def skew(w) -> np.ndarray:
    """[[w]]× (3, 3) with [[w]]× b = w × b, w (3,)."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def so3_exp(phi) -> np.ndarray:
    """Rotation matrix exp([[φ]]×) (3, 3) of a rotation vector φ (3,), rad (Rodrigues)."""
    out = np.empty((3, 3))
    so3_exp_into(float(phi[0]), float(phi[1]), float(phi[2]), out)
    return out


@njit(cache=True)
def so3_exp_into(x, y, z, out):
    """exp([[φ]]×) of φ = (x, y, z) rad into out (3, 3) (Rodrigues; compiled, for the kernels
    of the closed loop)."""
    th2 = x * x + y * y + z * z
    if th2 < 1e-12:
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    out[0, 0], out[0, 1], out[0, 2] = 1.0 - b * (yy + zz), b * xy - a * z, b * xz + a * y
    out[1, 0], out[1, 1], out[1, 2] = b * xy + a * z, 1.0 - b * (xx + zz), b * yz - a * x
    out[2, 0], out[2, 1], out[2, 2] = b * xz - a * y, b * yz + a * x, 1.0 - b * (xx + yy)


def quat_from_matrix(R) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of rotation matrices R (..., 3, 3); sign chosen with w >= 0.

    Shepperd's method: the largest of 4w², 4x², 4y², 4z² (from the trace and the diagonal) gives
    its component by a square root, the other three come from off-diagonal sums and differences
    divided by it, so every component is as accurate as R (an error δ in R moves q by ~δ; taking
    each component's own square root would move a small one by ~√δ)."""
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    m00, m01, m02 = m[:, 0, 0], m[:, 0, 1], m[:, 0, 2]
    m10, m11, m12 = m[:, 1, 0], m[:, 1, 1], m[:, 1, 2]
    m20, m21, m22 = m[:, 2, 0], m[:, 2, 1], m[:, 2, 2]
    four_sq = np.stack([1.0 + m00 + m11 + m22, 1.0 + m00 - m11 - m22,
                        1.0 - m00 + m11 - m22, 1.0 - m00 - m11 + m22], axis=1)  # 4w², 4x², 4y², 4z²
    k = np.argmax(four_sq, axis=1)
    big = np.sqrt(np.maximum(four_sq[np.arange(m.shape[0]), k], 1e-300))  # 2 × the largest component
    # 4 × (each pair of components) from the off-diagonal entries
    wx, wy, wz = m21 - m12, m02 - m20, m10 - m01
    xy, xz, yz = m01 + m10, m02 + m20, m12 + m21
    rows = {0: (big * big, wx, wy, wz), 1: (wx, big * big, xy, xz),
            2: (wy, xy, big * big, yz), 3: (wz, xz, yz, big * big)}
    q = np.empty((m.shape[0], 4))
    for j, parts in rows.items():
        sel = k == j
        if np.any(sel):
            q[sel] = np.stack([p[sel] for p in parts], axis=1) / (2.0 * big[sel, None])
    q *= np.where(q[:, :1] < 0.0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q.reshape(R.shape[:-2] + (4,))


def quaternion_matrix_rows(w, x, y, z):
    """The rotation matrix of a unit quaternion (w, x, y, z) as three rows of three entries — the
    one definition of q → R, written on plain arithmetic so floats, numpy arrays (elementwise)
    and torch tensors (autodiff) all use it."""
    return ((1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)),
            (2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)),
            (2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)))


_rows_compiled = njit(cache=True)(quaternion_matrix_rows)


@njit(cache=True)
def quaternion_matrix_into(w, x, y, z, out):
    """``quaternion_matrix_rows`` of a unit quaternion (w, x, y, z) into out (3, 3) (compiled)."""
    rows = _rows_compiled(w, x, y, z)
    for i in range(3):
        for j in range(3):
            out[i, j] = rows[i][j]


def matrix_from_quat(q) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions q (..., 4) (w, x, y, z); q is normalised first."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    rows = quaternion_matrix_rows(q[..., 0], q[..., 1], q[..., 2], q[..., 3])
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)
