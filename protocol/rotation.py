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

__all__ = ["STANDARD_GRAVITY", "GRAVITY", "cross", "skew", "so3_exp", "quat_from_matrix", "matrix_from_quat",
           "quaternion_matrix_rows"]

STANDARD_GRAVITY = 9.81                        # m/s², |g|: every part of the system uses this value
GRAVITY = (0.0, 0.0, -STANDARD_GRAVITY)        # g in the world frame (z up), m/s²


def cross(a, b) -> np.ndarray:
    """a × b for (3,) vectors (numpy's cross costs ~40 µs per call; this ~2 µs)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def skew(w) -> np.ndarray:
    """[[w]]× (3, 3) with [[w]]× b = w × b, w (3,)."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def so3_exp(phi) -> np.ndarray:
    """Rotation matrix exp([[φ]]×) (3, 3) of a rotation vector φ (3,), rad (Rodrigues)."""
    x, y, z = float(phi[0]), float(phi[1]), float(phi[2])
    th2 = x * x + y * y + z * z
    if th2 < 1e-12:
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    return np.array(
        [
            [1.0 - b * (yy + zz), b * xy - a * z, b * xz + a * y],
            [b * xy + a * z, 1.0 - b * (xx + zz), b * yz - a * x],
            [b * xz - a * y, b * yz + a * x, 1.0 - b * (xx + yy)],
        ]
    )


def quat_from_matrix(R) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of rotation matrices R (..., 3, 3); sign chosen with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    flat = R.reshape(-1, 3, 3)
    m00, m11, m22 = flat[:, 0, 0], flat[:, 1, 1], flat[:, 2, 2]
    q = np.empty((flat.shape[0], 4))
    q[:, 0] = 0.5 * np.sqrt(np.maximum(0.0, 1.0 + m00 + m11 + m22))
    q[:, 1] = 0.5 * np.sqrt(np.maximum(0.0, 1.0 + m00 - m11 - m22))
    q[:, 2] = 0.5 * np.sqrt(np.maximum(0.0, 1.0 - m00 + m11 - m22))
    q[:, 3] = 0.5 * np.sqrt(np.maximum(0.0, 1.0 - m00 - m11 + m22))
    q[:, 1] = np.copysign(q[:, 1], flat[:, 2, 1] - flat[:, 1, 2])
    q[:, 2] = np.copysign(q[:, 2], flat[:, 0, 2] - flat[:, 2, 0])
    q[:, 3] = np.copysign(q[:, 3], flat[:, 1, 0] - flat[:, 0, 1])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q.reshape(R.shape[:-2] + (4,))


def quaternion_matrix_rows(w, x, y, z):
    """The rotation matrix of a unit quaternion (w, x, y, z) as three rows of three entries — the
    one definition of q → R, written on plain arithmetic so floats, numpy arrays (elementwise)
    and torch tensors (autodiff) all use it."""
    return ((1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)),
            (2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)),
            (2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)))


def matrix_from_quat(q) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions q (..., 4) (w, x, y, z); q is normalised first."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    rows = quaternion_matrix_rows(q[..., 0], q[..., 1], q[..., 2], q[..., 3])
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)
