"""Evaluation against ground truth (section 3-4): per-lap MAE of p, v, ξ and ξ̇."""
from __future__ import annotations

import numpy as np

__all__ = ["tracking_errors", "lap_metrics"]


def tracking_errors(path, true_position, true_velocity):
    """ξ (3-10) and its time derivative from the true state.

    true_position (M, 3) m, true_velocity (M, 3) m/s → (ξ (M,) m, ξ̇ (M,) m/s). With e = p − σ(λ*)
    orthogonal to the path's tangent, ξ̇ = (e/‖e‖)·v.
    """
    cp = path.closest(true_position)
    xi = cp.distance
    unit = cp.offset / np.maximum(xi, 1e-12)[:, None]
    xi_dot = (unit * true_velocity).sum(1)
    return xi, xi_dot


def lap_metrics(path, est_position, est_velocity, true_position, true_velocity) -> dict:
    """MAE over one lap's estimator steps: mae_p, mae_v (Euclidean norms of estimate − truth),
    mae_xi, mae_xi_dot (|ξ|, |ξ̇| from the truth). Inputs (M, 3); values in m and m/s."""
    xi, xi_dot = tracking_errors(path, true_position, true_velocity)
    return {
        "mae_p": float(np.mean(np.linalg.norm(est_position - true_position, axis=1))),
        "mae_v": float(np.mean(np.linalg.norm(est_velocity - true_velocity, axis=1))),
        "mae_xi": float(np.mean(np.abs(xi))),
        "mae_xi_dot": float(np.mean(np.abs(xi_dot))),
    }
