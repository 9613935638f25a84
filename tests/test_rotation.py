"""uwb_ibe.protocol.rotation's quaternion ↔ matrix conversions against each other and Rodrigues."""
import numpy as np

from uwb_ibe.protocol.rotation import matrix_from_quat, quat_from_matrix, so3_exp


def _unit_quaternions(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q * np.where(q[:, :1] < 0, -1.0, 1.0)


def test_quaternion_of_a_matrix_round_trips_over_all_rotations():
    rng = np.random.default_rng(1)
    q = _unit_quaternions(rng, 20000)
    # and the awkward ones: near 180° about each axis (w ≈ 0), and near identity
    q = np.vstack([q, [[1e-9, 1, 0, 0], [1e-9, 0, 1, 0], [1e-9, 0, 0, 1], [1, 1e-9, -1e-9, 1e-9]]])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    np.testing.assert_allclose(quat_from_matrix(matrix_from_quat(q)), q, rtol=0, atol=2e-15)
    # against Rodrigues: the rotation by φ is the quaternion (cos |φ|/2, sin |φ|/2 φ/|φ|)
    phi = rng.normal(size=(200, 3))
    th = np.linalg.norm(phi, axis=1)
    q_ref = np.hstack([np.cos(th / 2)[:, None], np.sin(th / 2)[:, None] * phi / th[:, None]])
    q_ref *= np.where(q_ref[:, :1] < 0, -1.0, 1.0)
    np.testing.assert_allclose(quat_from_matrix(np.stack([so3_exp(p) for p in phi])), q_ref, rtol=0, atol=1e-14)


def test_a_small_change_of_the_matrix_is_a_small_change_of_the_quaternion():
    """Every component as accurate as R: a 1e-13 change of a near-identity R (the attitude of a
    hovering vehicle, components of 1e-7) moves q by ~1e-13, not by √1e-13 ≈ 3e-7."""
    rng = np.random.default_rng(2)
    q = np.array([1.0, 1e-7, -3e-8, 2e-9])
    q /= np.linalg.norm(q)
    R = matrix_from_quat(q)
    for _ in range(100):
        dR = rng.normal(0, 1e-13, (3, 3))
        assert np.abs(quat_from_matrix(R + dR) - quat_from_matrix(R)).max() < 1e-12
