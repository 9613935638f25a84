"""Canonical example messages of every type (small, deterministic) for the contract tests and
the golden encodings in tests/golden/. Regenerate the golden files only on a deliberate wire
change: ``UPDATE_GOLDEN=1 .venv/bin/python -m pytest tests/test_protocol.py -k golden``."""
import numpy as np

from uwb_ibe.protocol.messages import make_message


def _log_body(n_imu=10, n_baro=2, n_range=4, n_est=2, truth=True):
    t = np.arange(n_imu) * 1e-3
    body = {
        "iteration": 3,
        "baro_offset": 0.125,
        "imu_time": t,
        "accel": np.tile([0.0, 0.0, 9.81], (n_imu, 1)),
        "gyro": np.zeros((n_imu, 3)),
        "baro_time": np.arange(n_baro) * 0.02,
        "baro_altitude": np.full(n_baro, 1.5),
        "range_time": np.arange(n_range) * 5e-3,
        "range_anchor": np.arange(n_range, dtype=np.int32) % 4,
        "range": np.array([3.0, 4.0, 5.0, 6.0])[:n_range],
        "est_time": np.arange(n_est) * 5e-3,
        "est_position": np.tile([1.0, 2.0, 1.5], (n_est, 1)),
        "est_velocity": np.tile([1.5, 0.0, 0.0], (n_est, 1)),
        "est_quaternion": np.tile([1.0, 0.0, 0.0, 0.0], (n_est, 1)),
        "est_eta": np.array([0.0, 0.0075])[:n_est],
    }
    if truth:
        body["true_position"] = body["est_position"] + 0.01
        body["true_velocity"] = body["est_velocity"].copy()
        body["true_quaternion"] = body["est_quaternion"].copy()
        body["range_los"] = np.array([True, False, True, True])[:n_range]
    return body


ANCHORS = np.array([[0.0, 0.0, 0.5], [6.0, 0.0, 2.5], [6.0, 5.0, 0.5], [0.0, 5.0, 2.5]])
WAYPOINTS = np.array([[2.0, 1.5, 1.5], [4.0, 1.5, 1.8], [4.5, 3.5, 1.5], [2.0, 3.5, 1.2]])
THETA = np.array([[0.0, 0.1, 0.2], [0.0, 0.0, 0.0], [0.05, 0.0, -0.05], [0.3, 0.2, 0.1]])


def examples():
    """type → a valid message of that type."""
    return {
        "hello": make_message("hello", "veh-1", 1, {
            "framework": "mc", "setup": "test", "anchors": ANCHORS, "waypoints": WAYPOINTS,
            "parametrization": "piecewise_linear", "n_basis": 3, "tuning": {"forgetting": 0.9, "n_prior_samples": 100}}),
        "welcome": make_message("welcome", "server", 1, {
            "session": "veh-1", "framework": "mc", "iteration": 2, "baro_offset": 0.1,
            "parametrization": "piecewise_linear", "n_basis": 3, "theta_mean": THETA, "theta_var": THETA ** 2}, re=1),
        "iteration_log": make_message("iteration_log", "veh-1", 2, _log_body()),
        "bias_update": make_message("bias_update", "server", 2, {
            "iteration": 3, "status": "updated", "parametrization": "piecewise_linear", "n_basis": 3,
            "theta_mean": THETA, "theta_var": THETA ** 2 + 1e-3, "baro_offset": 0.12,
            "diagnostics": {"n_range": 4, "note": "example"}, "timings": {"total": 0.25}}, re=2),
        "heartbeat": make_message("heartbeat", "veh-1", 3, {"time": 1234.5}),
        "error": make_message("error", "server", 4, {"code": "bad_field", "reason": "iteration_log.range is missing"}, re=3),
    }
