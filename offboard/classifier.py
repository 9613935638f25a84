"""Reliable-range classifier of the RIBE framework, thesis chapter 6 "Classifier", (6-2)–(6-6).

A lap's UWB ranges Z_uwb(j), sorted by time, are cut into consecutive subsequences of N_a
ranges (6-2), N_a = A the number of anchors (round robin: one range per anchor). Per
subsequence n, every combination C^i of N_rel of its N_a ranges (N_c = C(N_a, N_rel), 21 for the
thesis's 5 of 7, 6-1-1) gets a least-squares position estimate, fused with the barometer samples
l ∈ Z_bar(j),n that lie within the time the subsequence spans, and its residual (6-4)/(6-5)

    r^i_n = min_p  Σ_{k∈C^i} (z_k − ‖a_k − p‖)² / Σ_uwb  +  Σ_l (z_l − o_bar − p_z)² / Σ_bar,

dimensionless (divided by the variances Σ_uwb = uwb_std², Σ_bar = baro_std²); o_bar is the
barometer offset the spline MAP estimator of the previous lap provides. The combination with the
lowest residual is reliable (6-3); the union over subsequences is Z_uwb,rel(j) and the rest,
together with the ranges of the last incomplete subsequence, is Z_uwb,unrel(j) (6-6).

Additions to the thesis, all optional and documented where they act:

* Motion compensation. With ``velocity`` v_n (S, 3) m/s given, the position at range k is
  modelled as p + v_n (t_k − t_mid,n) and at barometer sample l as p_z + v_n,z (t_l − t_mid,n),
  t_mid,n = (t_first + t_last)/2 of the subsequence; p is then the position at t_mid,n. A
  7-range subsequence at 200 Hz spans 30 ms, i.e. ±2 cm at 1.5 m/s, not negligible against
  σ_uwb = 5 cm. In the range term this is the same as moving the anchors to a_k − v_n (t_k − t_mid).
* The LS is over measurements, not anchors: a subsequence of an irregular log that holds the
  same anchor twice still has N_a measurements and C(N_a, N_rel) combinations of them.
* Initial guess: the caller's (S, 3) positions (e.g. the onboard estimate at t_mid) or, if none,
  a closed-form linear multilateration on all N_a ranges of the subsequence (the range equations
  minus their mean, rows scaled to ≈ σ_uwb noise, the barometer mean as an extra row, and a
  1e-6-of-trace Tikhonov pull to the anchor centroid + 1 m up so that coplanar anchors without
  barometer stay solvable).

All S × N_c problems are solved at once (``uwb_ibe.offboard.combination_ls``: a batched modified Newton
method with line search, a few iterations from the start above). Memory is bounded by solving
blocks of subsequences (one block for A = 7; several only for large C(A, N_rel)). Its time
per lap is in docs/benchmarks.md (``benchmarks/offboard.py``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from itertools import combinations
from math import comb

import numpy as np

from uwb_ibe.offboard.combination_ls import _gauss_newton, _linear_start

__all__ = ["Classification", "classify_reliable", "subsequence_mid_times", "combination_table"]

#: largest number of float64 elements of one block's (block·C, N_rel, 3) anchor table
_BLOCK_ELEMENTS = 1_000_000


@dataclass
class Classification:
    """Result of ``classify_reliable`` for one lap.

    reliable:     (Nr,) bool, per range in the input (log) order: in Z_uwb,rel(j) (6-6).
    subsequence:  (Nr,) int, index n ∈ [0, S) of the subsequence (6-2) each range belongs to,
                  −1 for the ranges of the last, incomplete subsequence (never reliable).
    residual:     (S,) lowest residual r^i_n (6-3)/(6-4) per subsequence, dimensionless.
    position:     (S, 3) LS position of the chosen combination, m (at t_mid with motion
                  compensation).
    diagnostics:  dict: ``n_subsequences``, ``n_combinations``, ``n_reliable``, ``n_unclassified``
                  (ints), ``n_baro`` (S,) int barometer samples per subsequence,
                  ``combinations`` (C, N_rel) int index table into a subsequence's time-sorted
                  ranges, ``chosen`` (S,) int row of that table, ``last_step_m`` (float, m, the
                  largest step of the last iteration), ``n_unconverged`` (int, problems whose
                  last step exceeded 1e-6 m: raise ``iterations`` if it matters); with
                  ``los``: ``precision`` = P(LOS | reliable)
                  and ``recall`` = P(reliable | LOS) over the classified ranges (floats, NaN when
                  the denominator is empty); with ``return_all``: ``residual_all`` (S, C) and
                  ``position_all`` (S, C, 3).
    """

    reliable: np.ndarray
    subsequence: np.ndarray
    residual: np.ndarray
    position: np.ndarray
    diagnostics: dict = field(default_factory=dict)


def combination_table(n_measurements: int, n_reliable: int) -> np.ndarray:
    """All C(n_measurements, n_reliable) combinations (``itertools.combinations`` order) as an
    int index table of shape (C, n_reliable)."""
    table = np.array(list(combinations(range(n_measurements), n_reliable)), dtype=np.intp)
    return table.reshape(comb(n_measurements, n_reliable), n_reliable)


def subsequence_mid_times(range_time, n_anchors: int) -> np.ndarray:
    """Mid times t_mid,n = (t_first + t_last)/2, s, of the S = Nr // n_anchors complete
    subsequences (6-2) of a lap's ranges (range_time (Nr,), s, any order): where a caller
    evaluates its onboard estimate for ``initial_position`` and ``velocity`` (S, 3)."""
    t = np.sort(np.asarray(range_time, dtype=np.float64).ravel(), kind="stable")
    n_anchors = int(n_anchors)
    s = t.size // n_anchors
    t = t[: s * n_anchors].reshape(s, n_anchors)
    return 0.5 * (t[:, 0] + t[:, -1])


def _finite_1d(name, values, n=None):
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{name} has {arr.shape[0]} entries, expected {n}")
    bad = ~np.isfinite(arr)
    if bad.any():
        raise ValueError(f"{name} contains {int(bad.sum())} non-finite value(s) (NaN or inf), "
                         f"first at index {int(np.flatnonzero(bad)[0])}")
    return arr


def _per_subsequence(name, values, s):
    if values is None:
        return None
    arr = np.asarray(values, dtype=np.float64)
    if arr.shape != (s, 3):
        raise ValueError(f"{name} must have shape (S, 3) = ({s}, 3), one row per complete "
                         f"subsequence, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains non-finite values (NaN or inf)")
    return arr


def classify_reliable(range_time, range_anchor, ranges, anchors, n_reliable=5, *,
                      baro_time=None, baro_altitude=None, baro_offset=0.0,
                      uwb_std=0.05, baro_std=0.44, initial_position=None, velocity=None,
                      iterations=6, los=None, return_all=False) -> Classification:
    """Label each range of a lap reliable or not, (6-2)–(6-6).

    range_time (Nr,) s, range_anchor (Nr,) int in [0, A), ranges (Nr,) m: the lap's ranges in
    any order and at any rate. anchors (A, 3) m, A ≥ 4 (the subsequence length N_a = A).
    n_reliable: N_rel, 3 ≤ N_rel < A (thesis: 5 of 7). baro_time (Nb,) s, baro_altitude (Nb,) m
    and baro_offset (m, subtracted: z_l − o_bar) for the barometer term of (6-5); without them,
    or for a subsequence with no sample in [t_first, t_last], that term is absent.
    uwb_std, baro_std: σ_uwb, σ_bar, m (Σ = σ²). initial_position (S, 3) m: start of the
    iterations per complete subsequence (e.g. the onboard estimate at the times
    ``subsequence_mid_times`` gives), else a linear multilateration (module doc).
    velocity (S, 3) m/s: motion compensation about t_mid (an addition to (6-5), module doc).
    iterations: most (modified) Newton iterations per problem (``_gauss_newton``).
    los (Nr,) bool: line-of-sight truth, for the precision/recall diagnostics.
    return_all: also return every combination's residual and position in ``diagnostics``.

    Ranges are stably sorted by time (ties keep the input order); the results are mapped back
    to the input order. Raises ValueError for non-finite inputs, mismatched shapes, anchor ids
    out of range and N_rel outside [3, A).
    """
    anchors = np.asarray(anchors, dtype=np.float64)
    if anchors.ndim != 2 or anchors.shape[1] != 3:
        raise ValueError(f"anchors must have shape (A, 3), got {anchors.shape}")
    if not np.isfinite(anchors).all():
        raise ValueError("anchors contain non-finite values (NaN or inf)")
    n_anchor = anchors.shape[0]
    if n_anchor < 4:
        raise ValueError(f"the classifier needs at least 4 anchors, got {n_anchor}")
    if int(n_reliable) != n_reliable:
        raise ValueError(f"n_reliable must be an integer, got {n_reliable!r}")
    n_rel = int(n_reliable)
    if n_rel < 3:
        raise ValueError(f"n_reliable must be >= 3 (a 3-D position needs 3 ranges), got {n_rel}")
    if n_rel >= n_anchor:
        raise ValueError(f"n_reliable must be < the number of anchors N_a = {n_anchor} "
                         f"(otherwise nothing is classified), got {n_rel}")
    if not (np.isfinite(uwb_std) and uwb_std > 0 and np.isfinite(baro_std) and baro_std > 0):
        raise ValueError(f"uwb_std and baro_std must be positive, got {uwb_std}, {baro_std}")
    if not np.isfinite(baro_offset):
        raise ValueError(f"baro_offset must be finite, got {baro_offset}")
    if int(iterations) != iterations or iterations < 0:
        raise ValueError(f"iterations must be a non-negative integer, got {iterations!r}")

    t = _finite_1d("range_time", range_time)
    nr = t.shape[0]
    z = _finite_1d("ranges", ranges, nr)
    ids = np.asarray(range_anchor)
    if ids.shape != (nr,):
        raise ValueError(f"range_anchor must have shape ({nr},), got {ids.shape}")
    if not np.issubdtype(ids.dtype, np.integer):
        idf = np.asarray(ids, dtype=np.float64)
        if not (np.isfinite(idf).all() and np.all(idf == np.round(idf))):
            raise ValueError("range_anchor must hold integer anchor ids")
        ids = idf.astype(np.intp)
    if nr and (ids.min() < 0 or ids.max() >= n_anchor):
        raise ValueError(f"range_anchor holds ids outside [0, {n_anchor})")
    if los is not None:
        los = np.asarray(los, dtype=bool)
        if los.shape != (nr,):
            raise ValueError(f"los must have shape ({nr},), got {los.shape}")
    if (baro_time is None) != (baro_altitude is None):
        raise ValueError("baro_time and baro_altitude must be given together")
    if baro_time is not None:
        bt = _finite_1d("baro_time", baro_time)
        ba = _finite_1d("baro_altitude", baro_altitude, bt.shape[0])
        border = np.argsort(bt, kind="stable")
        bt, ba = bt[border], ba[border] - baro_offset
    else:
        bt = ba = np.zeros(0)

    # (6-2): time-sorted consecutive subsequences of N_a = A ranges
    table = combination_table(n_anchor, n_rel)
    n_comb = table.shape[0]
    order = np.argsort(t, kind="stable")
    s = nr // n_anchor
    idx = order[: s * n_anchor].reshape(s, n_anchor)         # (S, A) input indices
    p0 = _per_subsequence("initial_position", initial_position, s)
    vel = _per_subsequence("velocity", velocity, s)

    ts = t[idx]                                              # (S, A) s
    zs = z[idx]                                              # (S, A) m
    a = anchors[ids[idx]]                                    # (S, A, 3) m
    t_mid = 0.5 * (ts[:, 0] + ts[:, -1]) if s else np.zeros(0)
    if vel is not None:              # p + v (t_k − t_mid) in the range term ⇔ a_k − v (t_k − t_mid)
        a = a - vel[:, None, :] * (ts - t_mid[:, None])[..., None]

    # barometer samples in [t_first, t_last] of each subsequence, padded to (S, L)
    lo = np.searchsorted(bt, ts[:, 0], side="left") if s else np.zeros(0, np.intp)
    hi = np.searchsorted(bt, ts[:, -1], side="right") if s else np.zeros(0, np.intp)
    nb = (hi - lo).astype(np.intp)
    width = int(nb.max()) if s else 0
    if width:
        cols = lo[:, None] + np.arange(width)[None, :]
        mask = np.arange(width)[None, :] < nb[:, None]
        cols = np.where(mask, cols, 0)
        y = ba[cols]
        if vel is not None:
            y = y - vel[:, 2:3] * (bt[cols] - t_mid[:, None])
        y = np.where(mask, y, 0.0)
        ybar = y.sum(axis=1) / np.maximum(nb, 1)
        scatter = np.where(mask, (y - ybar[:, None]) ** 2, 0.0).sum(axis=1)
    else:
        ybar = np.zeros(s)
        scatter = np.zeros(s)
    nbf = nb.astype(np.float64)

    if p0 is None:
        p0 = _linear_start(a, zs, nbf, ybar, uwb_std, baro_std) if s else np.zeros((0, 3))

    # (6-4)/(6-5) for all S × C problems, in blocks of subsequences to bound memory
    block = max(1, _BLOCK_ELEMENTS // (n_comb * n_rel * 3))
    pos_all = np.empty((s, n_comb, 3))
    res_all = np.empty((s, n_comb))
    last, unconverged = 0.0, 0
    for b0 in range(0, s, block):
        sl = slice(b0, min(s, b0 + block))
        pos_all[sl], res_all[sl], step, n_unc = _gauss_newton(
            a[sl], zs[sl], table, nbf[sl], ybar[sl], scatter[sl], p0[sl],
            uwb_std, baro_std, int(iterations))
        last, unconverged = max(last, step), unconverged + n_unc

    # (6-3): lowest residual per subsequence; (6-6): union over subsequences
    chosen = np.argmin(res_all, axis=1) if s else np.zeros(0, np.intp)
    rows = np.arange(s)
    mask_sorted = np.zeros((s, n_anchor), dtype=bool)
    mask_sorted[rows[:, None], table[chosen]] = True
    reliable = np.zeros(nr, dtype=bool)
    reliable[idx] = mask_sorted
    subsequence = np.full(nr, -1, dtype=np.intp)
    subsequence[idx] = rows[:, None]

    diagnostics = {
        "n_subsequences": int(s),
        "n_combinations": int(n_comb),
        "n_reliable": int(reliable.sum()),
        "n_unclassified": int(nr - s * n_anchor),
        "n_baro": nb,
        "combinations": table,
        "chosen": chosen,
        "last_step_m": float(last),
        "n_unconverged": int(unconverged),
    }
    if los is not None:
        classified = subsequence >= 0
        tp = np.count_nonzero(reliable & los & classified)
        n_rel_total = np.count_nonzero(reliable & classified)
        n_los = np.count_nonzero(los & classified)
        diagnostics["precision"] = float(tp / n_rel_total) if n_rel_total else float("nan")
        diagnostics["recall"] = float(tp / n_los) if n_los else float("nan")
    if return_all:
        diagnostics["residual_all"] = res_all
        diagnostics["position_all"] = pos_all
    return Classification(reliable=reliable, subsequence=subsequence,
                          residual=res_all[rows, chosen], position=pos_all[rows, chosen],
                          diagnostics=diagnostics)
