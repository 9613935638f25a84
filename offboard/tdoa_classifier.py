"""Reliable TDOA range differences: the classifier (6-2)–(6-6) of RIBE for differences.

The thesis's classifier picks, in every subsequence of ranges, the combination of N_rel anchors
whose ranges agree best on one position. A TDOA row involves two anchors, so the combinations are
of anchors, not of rows: for every set E of A − N_rel anchors left out, the rows of the other
anchors alone (neither B nor A in E) fit one position per window, and the set whose fit leaves
the least residual per degree of freedom wins; its rows are reliable.

Per window w of ``window_s`` seconds, the rows are linearised about a trajectory p̂(t) (the lap's
first MAP): ρ_k = z_k − h_k(p̂(t_k)) − c_{B_k A_k} ≈ g_k·δ_w + ν_k, with h the difference model,
g_k = ∂h_k/∂p (``uwb_ibe.protocol.ranging.model_gradient``) and δ_w the window's position
correction. c_BA is the median of the pair's ρ over the lap: each pair's constant (the anchors'
offsets, and the part of a shift of the whole lap that a constant takes), so that what is tested
is the agreement within the window, not the anchors' offsets. The least squares of every window
and every set are sums over rows (``np.bincount``), vectorised over all of them at once.

A window whose differences all agree (their residual per degree of freedom within
``consistency_sigmas`` standard deviations of its χ² value) keeps them all: anchors are left out
only where the rows disagree. What it cannot see: an anchor NLOS over most of the lap, whose
pairs' medians are then NLOS, so that its line-of-sight part looks biased instead; and anchors of
one height layer obstructed together (obstacles standing on the floor, the lower anchors behind
them): their excess enters every difference to an upper anchor with the sign of a climb, the
first MAP climbs there, and linearised about it the window's differences agree.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np

from uwb_ibe.protocol.ranging import model_distance, model_gradient

__all__ = ["DifferenceClassification", "classify_differences", "WINDOW_S"]

#: s, the window over which one position correction is fitted
WINDOW_S = 0.1


@dataclass
class DifferenceClassification:
    """reliable (Nr,) bool; excluded (W, A − N_rel) the anchors left out in each window (−1: none,
    the window's rows agree, or it had too few to choose); residual (W,) the winning set's residual per degree of
    freedom, dimensionless (σ_uwb² units); diagnostics."""

    reliable: np.ndarray
    excluded: np.ndarray
    residual: np.ndarray
    diagnostics: dict


def classify_differences(range_time, anchor, reference, values, anchors, positions, n_reliable: int,
                         uwb_std: float, window_s: float = WINDOW_S,
                         consistency_sigmas: float = 3.0) -> DifferenceClassification:
    """The classification above. range_time (Nr,) s, anchor (Nr,) B, reference (Nr,) A, values
    (Nr,) m, anchors (A, 3) m, positions (Nr, 3) m: p̂ at each row's time; n_reliable N_rel (the
    anchors kept, < A); uwb_std σ of a difference, m."""
    anchor = np.asarray(anchor, dtype=np.int64)
    reference = np.asarray(reference, dtype=np.int64)
    n_anchors = int(np.asarray(anchors).shape[0])
    n_out = n_anchors - int(n_reliable)
    if not 0 < n_out < n_anchors:
        raise ValueError(f"n_reliable must be between 1 and {n_anchors - 1}, got {n_reliable}")
    rho = np.asarray(values, dtype=np.float64) - model_distance(anchors, anchor, reference, positions)
    pair = anchor * n_anchors + reference
    pairs, inverse = np.unique(pair, return_inverse=True)
    constant = np.array([np.median(rho[inverse == k]) for k in range(pairs.size)])
    rho = (rho - constant[inverse]) / uwb_std
    g = model_gradient(anchors, anchor, reference, positions) / uwb_std
    t = np.asarray(range_time, dtype=np.float64)
    w = np.floor((t - t.min()) / window_s).astype(np.int64) if t.size else np.zeros(0, np.int64)
    n_win = int(w.max()) + 1 if w.size else 0
    # per-row products of the normal equations: gᵀg (6 entries), gᵀρ (3), ρ² (1)
    products = np.stack([g[:, 0] * g[:, 0], g[:, 0] * g[:, 1], g[:, 0] * g[:, 2], g[:, 1] * g[:, 1],
                         g[:, 1] * g[:, 2], g[:, 2] * g[:, 2], g[:, 0] * rho, g[:, 1] * rho, g[:, 2] * rho,
                         rho * rho, np.ones_like(rho)], axis=1)
    sets = np.array([[-1] * n_out] + list(combinations(range(n_anchors), n_out)), dtype=np.int64)
    cost = np.full((sets.shape[0], n_win), np.inf)
    dofs = np.zeros((sets.shape[0], n_win))
    for i, out in enumerate(sets):
        keep = ~(np.isin(anchor, out) | np.isin(reference, out))
        sums = np.stack([np.bincount(w[keep], weights=products[keep, j], minlength=n_win) for j in range(11)], axis=1)
        N = sums[:, [0, 1, 2, 1, 3, 4, 2, 4, 5]].reshape(n_win, 3, 3)
        b = sums[:, 6:9]
        dof = sums[:, 10] - 3.0
        det = np.linalg.det(N)
        ok = (dof >= 1.0) & (np.abs(det) > 1e-9 * np.maximum(np.einsum("wii->w", N), 1e-300) ** 3)
        delta = np.zeros((n_win, 3))
        if ok.any():
            delta[ok] = np.linalg.solve(N[ok], b[ok][:, :, None])[:, :, 0]
        cost[i, ok] = (sums[ok, 9] - np.einsum("wi,wi->w", b[ok], delta[ok])) / dof[ok]
        dofs[i] = dof
    # a window whose rows all agree (their residual per degree of freedom within its χ² spread)
    # keeps them all: anchors are left out only where the window's rows disagree
    consistent = cost[0] <= 1.0 + consistency_sigmas * np.sqrt(2.0 / np.maximum(dofs[0], 1.0))
    cost[0] = np.where(consistent, -np.inf, np.inf)
    best = np.argmin(cost, axis=0) if n_win else np.zeros(0, np.int64)
    chosen = (cost[best, np.arange(n_win)] < np.inf) if n_win else np.zeros(0, bool)
    excluded = np.where(chosen[:, None], sets[best], -1)
    out_rows = excluded[w]                                   # (Nr, A − N_rel)
    # a window too short to judge keeps its rows, as one whose rows agree
    reliable = ~chosen[w] | ~np.any((out_rows == anchor[:, None]) | (out_rows == reference[:, None]), axis=1)
    residual = np.where(chosen & (best > 0), cost[best, np.arange(n_win)], np.nan)
    left_out = excluded[chosen & (best > 0)].ravel()
    counts = np.bincount(left_out, minlength=n_anchors) if left_out.size else np.zeros(n_anchors, int)
    return DifferenceClassification(reliable, excluded, residual,
                                    {"windows": n_win, "windows_chosen": int(chosen.sum()),
                                     "reliable_share": float(reliable.mean()) if reliable.size else 0.0,
                                     **{f"excluded_share_{a}": float(counts[a] / max(1, chosen.sum()))
                                        for a in range(n_anchors)}})
