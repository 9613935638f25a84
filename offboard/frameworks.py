"""Offboard frameworks: how one lap's log becomes the range-error set B(j) (2-5).

Each pipeline maps (session, log) → ``RangeErrors``: for every range k its anchor, path variable
η_k (2-3)/(2-4) and error e_k = z_k − ‖p_a − p(t_k)‖ (2-2), plus the barometer offset estimate
and diagnostics. The session feeds the errors to the RLS filter (``uwb_ibe.offboard.rls``).

* ``mc`` — the thesis's motion-capture best case: p(t_k) is the log's ground truth.
* ``ribe-thesis`` — chapter 6 as written: the classifier (6-2)–(6-6) picks the reliable ranges,
  the spline MAP estimator (6-7)–(6-9) fits the lap's trajectory to the IMU, the barometer and
  the reliable ranges (least squares, an antenna offset per anchor started at zero), and p(t_k)
  is that trajectory — for every range, reliable or not. No ground truth.
* ``ribe`` — the same pipeline with this project's additions (``uwb_ibe.protocol.tuning.RibeTuning``,
  each a key whose "off" value is the thesis's method): the classifier on ranges less the
  learned antenna offsets, with motion compensation and a temporal vote; a second
  classification on the first lap; the MAP with an attitude prior, the learned offsets as a
  prior and a Huber loss after a least-squares start; a refinement that drops the reliable
  ranges the MAP contradicts; the MAP's departure and conditioning checks; the held-out check
  of the new θ (uwb_ibe.offboard.session).
* ``ribe-var`` — the same errors; the vehicle uses only the variance profile (F-3).
* ``ribe-const`` — the errors replaced by their mean per anchor, so the RLS filter learns a
  constant bias (F-4), with one variance per anchor (the thesis applies only the mean).
* ``ibe`` — chapter 5: the MAP over all ranges with a bias trajectory per anchor (N_c = 6 or 8
  control points, tuning ``bias_control_points``), errors of all ranges from its trajectory.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from uwb_ibe.offboard.tdoa_classifier import classify_differences
from uwb_ibe.offboard.lap_map import (STRICT_REFINE_PASSES, _lap_imu, _solve_again, _solve_lap_map, drop_outlier_anchors,
                              identified_offsets, positions_at, range_errors, refine_reliable)
from uwb_ibe.protocol.tuning import RibeTuning

__all__ = ["RangeErrors", "LapRejected", "LapPipeline", "PIPELINES"]


class LapRejected(ValueError):
    """The lap cannot be used (the reason says why); the previous θ is kept. ``diagnostics``:
    what was measured on the way (e.g. the MAP's conditioning), reported with the reason."""

    def __init__(self, reason: str, diagnostics: dict | None = None):
        super().__init__(reason)
        self.diagnostics = dict(diagnostics or {})


@dataclass
class RangeErrors:
    """B(j): anchor (M,) int, eta (M,) m, error (M,) m; baro_offset m; diagnostics; timings s.

    antenna_offset (A,) m: the lap's constant offset per anchor (RIBE's MAP), which the session
    keeps for the next lap's classifier and MAP prior; squared_residual (M,) m²: if set, the
    targets of the variance filter instead of (e − b̄(η))² (ribe-const: one variance per anchor).
    reference (M,): for TDOA range differences the anchor A of each row (``uwb_ibe.protocol.ranging``),
    error then e_B − e_A.
    """

    anchor: np.ndarray
    eta: np.ndarray
    error: np.ndarray
    baro_offset: float
    diagnostics: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    trajectory: object = None          # the MAP result (RIBE, IBE), for replay outputs
    reliable: np.ndarray | None = None  # (M,) the classifier's verdict (RIBE)
    antenna_offset: np.ndarray | None = None
    squared_residual: np.ndarray | None = None
    baro_offset_std: float = float("nan")  # m, the std of baro_offset (nan: not known)
    reference: np.ndarray | None = None  # (M,) the TDOA rows' reference anchors (None: two-way ranges)


@runtime_checkable
class LapPipeline(Protocol):
    """What the server runs on one lap (every value of ``PIPELINES``): ``session`` the vehicle's
    ``uwb_ibe.offboard.session.Session`` (its ``tuning``, ``anchors``, ``path``, learned offsets), ``log``
    the lap's iteration_log body (protocol/README.md) → the lap's ``RangeErrors``; LapRejected
    when the lap cannot be used."""

    def __call__(self, session, log) -> RangeErrors: ...


def mc_pipeline(session, log) -> RangeErrors:
    """Range errors from the ground truth in the log (the thesis's motion-capture experiment)."""
    if "true_position" not in log:
        raise LapRejected("framework mc needs ground truth (true_position) in the iteration log")
    p = positions_at(log["range_time"], log["est_time"], log["true_position"])
    reference = log.get("range_reference") if getattr(session, "tdoa", False) else None
    e = range_errors(session.anchors, log["range_anchor"], log["range"], p, reference)
    eta = session.path.closest(p).eta
    # barometer offset from the truth: mean of altitude − true height over the lap
    if log["baro_time"].size:
        z_true = np.interp(log["baro_time"], log["est_time"], log["true_position"][:, 2])
        residual = log["baro_altitude"] - z_true
        baro_offset = float(np.mean(residual))
        baro_std = float(np.std(residual) / np.sqrt(residual.size))
    else:
        baro_offset, baro_std = session.baro_offset, float("nan")
    return RangeErrors(log["range_anchor"], eta, e, baro_offset, baro_offset_std=baro_std, reference=reference)


def temporal_vote(reliable, range_anchor, window: int, threshold: float) -> np.ndarray:
    """Temporal consistency of the classifier (an addition to the thesis's (6-3)): NLOS regions
    are contiguous along the path, so a range stays reliable only if its anchor was excluded in
    less than ``threshold`` of the ``window`` nearest subsequences (a centred moving average of
    the anchor's exclusion flags, in time order). reliable (Nr,) bool, range_anchor (Nr,) →
    (Nr,) bool, never more ranges than ``reliable``. window ≤ 1 disables it."""
    from scipy.ndimage import uniform_filter1d

    if window <= 1:
        return reliable
    out = reliable.copy()
    for a in np.unique(range_anchor):
        idx = np.flatnonzero(range_anchor == a)
        excluded = uniform_filter1d((~reliable[idx]).astype(np.float64), size=int(window), mode="nearest")
        out[idx] = reliable[idx] & (excluded < threshold)
    return out


def _truth_at(log, times):
    if "true_position" not in log:
        return None
    return positions_at(times, log["est_time"], log["true_position"])


#: m, the step of the first lap's search for the common delay (RibeTuning's delay_search)
DELAY_SEARCH_STEP = 0.05


def _errors_from_map(session, log, result):
    """(2-2)–(2-5) for every range from the MAP trajectory, and the MAP's diagnostics; with the
    truth in the log also its position error: the median, the lap's mean error (``map_shift_x/y/z``,
    m: a common shift of the lap) and the median error less that shift."""
    if not result.converged:
        raise LapRejected(f"the spline MAP did not converge in {result.iterations} iterations "
                          f"(cost {result.cost[0]:.0f} → {result.cost[-1]:.0f})")
    diag = {"map_converged": True, "map_iterations": int(result.iterations),
            "map_cost_initial": float(result.cost[0]), "map_cost_final": float(result.cost[-1]),
            **{f"map_rms_{k}": v for k, v in result.rms.items()}, **map_plausibility(session, log, result)}
    p = result.position(log["range_time"])
    e = range_errors(session.anchors, log["range_anchor"], log["range"], p,
                     log["range_reference"] if getattr(session, "tdoa", False) else None)
    eta = session.path.closest(p).eta
    truth = _truth_at(log, log["range_time"])
    if truth is not None:
        diff = p - truth
        err = np.linalg.norm(diff, axis=1)
        diag["map_position_error_median"] = float(np.median(err))
        diag["map_position_error_p95"] = float(np.percentile(err, 95))
        # the error as a common shift of the lap (the weak direction of a small loop) and the rest
        shift = diff.mean(axis=0)
        diag.update({f"map_shift_{c}": float(v) for c, v in zip("xyz", shift)})
        diag["map_position_error_unshifted_median"] = float(np.median(np.linalg.norm(diff - shift, axis=1)))
    return eta, e, diag


def map_plausibility(session, log, result) -> dict:
    """The MAP's departure from the onboard estimate and its conditioning, as diagnostics
    (m): ``map_departure_median``/``_p95`` — ‖p_MAP(t) − p_onboard(t)‖ over the estimator samples;
    ``map_translation_std_x/y/z`` — the std of a common shift of the trajectory
    (``MapResult.translation_std``); ``map_offset_std_max``, ``map_baro_offset_std``. Raises
    LapRejected (with them) when the departure's 95th percentile exceeds ``max_map_departure`` (two-way
    ranges) or
    a translation std exceeds ``max_translation_std`` (ribe's tuning; 0 turns a check off):
    an onboard estimate that flew the lap is rarely a metre off everywhere, and a MAP that can
    shift the whole lap freely has put the shift into the offsets."""
    departure = np.linalg.norm(result.position(log["est_time"]) - log["est_position"], axis=1)
    diag = {"map_departure_median": float(np.median(departure)),
            "map_departure_p95": float(np.percentile(departure, 95)),
            **{f"map_translation_std_{c}": float(v) for c, v in zip("xyz", result.translation_std)},
            "map_baro_offset_std": float(result.baro_offset_std)}
    if result.offset_std is not None and result.offset_std.size:
        diag["map_offset_std_max"] = float(np.max(result.offset_std))
    tun = session.tuning
    checks = isinstance(tun, RibeTuning)   # ibe's tuning has no such checks; 0: no check (ribe-thesis)
    # the departure guards against free offsets that took a shift of the lap; a TDOA MAP holds its
    # offsets at zero, and its vehicle's own estimate near metal may be off by more than the limit
    limit = tun.max_map_departure if checks and not getattr(session, "tdoa", False) else 0.0
    if limit > 0 and diag["map_departure_p95"] > limit:
        raise LapRejected(f"the MAP trajectory departs from the onboard estimate by {diag['map_departure_p95']:.2f} m "
                          f"(95th percentile), more than max_map_departure = {limit:g} m", diag)
    limit = tun.max_translation_std if checks else 0.0
    worst = float(np.max(result.translation_std))
    if limit > 0 and not worst <= limit:
        raise LapRejected(f"the MAP is ill-conditioned: a common shift of the trajectory has std {worst:.3f} m, "
                          f"more than max_translation_std = {limit:g} m", diag)
    return diag


def _n_reliable(tun, n_anchors: int) -> int:
    """N_rel of the classifier: the tuning's ``n_reliable``, or max(3, A − 2); LapRejected unless below A."""
    n_rel = tun.n_reliable if tun.n_reliable else max(3, n_anchors - 2)
    if n_rel >= n_anchors:
        raise LapRejected(f"n_reliable = {n_rel} must be below the number of anchors ({n_anchors})")
    return n_rel


def _check_range_gap(log, max_gap: float) -> None:
    """LapRejected where the lap's ranges leave a gap longer than ``max_gap`` s (RIBE's max_range_gap)."""
    t_sorted = np.sort(log["range_time"])
    gap = float(np.max(np.diff(t_sorted))) if t_sorted.size > 1 else 0.0
    if gap > max_gap:
        raise LapRejected(f"a gap of {gap:.2f} s without ranges (more than max_range_gap = {max_gap:g} s)")


def ribe_tdoa_pipeline(session, log) -> RangeErrors:
    """RIBE on TDOA range differences (``uwb_ibe.protocol.ranging``): the spline MAP on every
    difference of the lap (z = ‖p_B − p‖ − ‖p_A − p‖ + o_B − o_A, least squares first, then the
    Huber loss ``huber_scale`` from its solution); the classifier of differences on its trajectory
    (``uwb_ibe.offboard.tdoa_classifier``: per window the set of ``n_reliable`` anchors whose
    differences agree best, where the window's differences disagree); the MAP again on the reliable
    differences, the refinement that drops those the MAP contradicts by more than
    ``refine_threshold`` σ_uwb, and the errors of every difference from the MAP trajectory. The
    MAP's antenna offsets are held at zero (``uwb_ibe.offboard.lap_map.TDOA_OFFSET_STD``): the
    constant part of each anchor's bias is learned in its profile instead. An anchor may miss a lap
    (four must take part)."""
    import time

    tun = session.tuning
    A = session.n_anchors
    reference = log["range_reference"]
    heard = np.bincount(np.concatenate([log["range_anchor"], reference]), minlength=A)
    if np.count_nonzero(heard) < 4:
        raise LapRejected(f"only anchor(s) {np.flatnonzero(heard).tolist()} took part in range differences this lap: "
                          "a position needs four")
    _check_range_gap(log, tun.max_range_gap)
    n_rel = _n_reliable(tun, A)
    t0 = time.perf_counter()
    imu = _lap_imu(session, log)
    every = np.ones(log["range"].size, bool)
    result = _solve_lap_map(session, log, every, imu)
    classified, cls_diag = every, {}
    if result.converged:
        # the classifier on the first MAP's trajectory, then the MAP on the reliable differences from it
        cls = classify_differences(log["range_time"], log["range_anchor"], reference, log["range"], session.anchors,
                                   result.position(log["range_time"]), n_rel, float(tun.uwb_std))
        if cls.reliable.sum() >= 4:
            classified, cls_diag = cls.reliable, cls.diagnostics
            result = _solve_again(session, log, imu, classified, result)
    rel, result = refine_reliable(session, log, imu, classified, classified, result, float(tun.refine_threshold), 1)
    t1 = time.perf_counter()
    eta, e, diag = _errors_from_map(session, log, result)
    t2 = time.perf_counter()
    diag.update({f"classifier_{k}": v for k, v in cls_diag.items()})
    diag["refine_dropped"] = int(classified.sum() - rel.sum())
    los = log.get("range_los")
    if los is not None and rel.any():
        diag["reliable_precision"] = float(np.mean(los[rel]))
        diag["reliable_recall"] = float(np.mean(rel[los])) if los.any() else float("nan")
    return RangeErrors(log["range_anchor"], eta, e, result.baro_offset, diag, {"map": t1 - t0, "errors": t2 - t1},
                       trajectory=result, reliable=rel, baro_offset_std=result.baro_offset_std, reference=reference)


def ribe_pipeline(session, log) -> RangeErrors:
    """Classifier → spline MAP on the reliable ranges → range errors of all ranges (chapter 6);
    TDOA range differences take ``ribe_tdoa_pipeline``."""
    import time

    from uwb_ibe.offboard.classifier import classify_reliable, subsequence_mid_times

    if getattr(session, "tdoa", False):
        return ribe_tdoa_pipeline(session, log)
    tun = session.tuning
    A = session.n_anchors
    heard = np.bincount(log["range_anchor"], minlength=A)
    if np.any(heard == 0):
        raise LapRejected(f"anchor(s) {np.flatnonzero(heard == 0).tolist()} sent no range this lap: "
                          "the classifier's subsequences need every anchor")
    _check_range_gap(log, tun.max_range_gap)
    n_rel = _n_reliable(tun, A)
    t0 = time.perf_counter()
    mid = subsequence_mid_times(log["range_time"], A)
    if mid.size == 0:
        raise LapRejected(f"the lap has fewer ranges ({log['range'].size}) than one subsequence of {A}")
    p_mid = positions_at(mid, log["est_time"], log["est_position"])
    # motion compensation (an addition of ribe; off in ribe-thesis's tuning)
    v_mid = positions_at(mid, log["est_time"], log["est_velocity"]) if tun.motion_compensation else None
    order = np.argsort(log["range_time"], kind="stable")

    # the additions of ribe (RibeTuning); ribe-thesis's tuning has each at its off value
    with_offsets = bool(tun.classifier_offsets)

    def classify(offsets, baro_offset):
        # the consistency test on ranges less the antenna offsets learned so far (an addition: real
        # offsets spread over ~0.3 m, six σ_uwb, and would make whole anchors look inconsistent)
        ranges = log["range"] - offsets[log["range_anchor"]] if offsets is not None and with_offsets else log["range"]
        cls = classify_reliable(log["range_time"], log["range_anchor"], ranges, session.anchors, n_rel,
                                baro_time=log["baro_time"], baro_altitude=log["baro_altitude"],
                                baro_offset=baro_offset, uwb_std=tun.uwb_std, baro_std=tun.baro_std,
                                initial_position=p_mid, velocity=v_mid, los=log.get("range_los"))
        rel = np.empty_like(cls.reliable)
        rel[order] = temporal_vote(cls.reliable[order], log["range_anchor"][order], int(tun.vote_window),
                                   float(tun.vote_threshold))
        if rel.sum() < 4:
            raise LapRejected("the classifier found fewer than 4 reliable ranges")
        return cls, rel

    learned = getattr(session, "antenna_offset", None)
    min_offset_ranges = int(tun.min_offset_ranges)

    def offsets_of(result, reliable):
        """The offsets this lap's MAP determines, for the classifier and the session, and the
        reliable ranges per anchor (A,) they were judged on."""
        n = np.bincount(log["range_anchor"][reliable], minlength=A)
        return identified_offsets(result.antenna_offset, n, min_offset_ranges, learned,
                                  common=float(tun.offset_deviation_std) > 0), n

    start = learned
    if learned is None and float(tun.offset_deviation_std) > 0 and float(tun.delay_search) > 0:
        # nothing learned yet and the anchors share a delay: the first classification tests the
        # ranges less the common delay under which most of them are consistent — tested raw, the
        # ranges whose NLOS excess cancels the delay look the most consistent, and the first MAP's
        # offsets (which every later lap starts from) take their delay
        delays = np.arange(-float(tun.delay_search), float(tun.delay_search) + 1e-9, DELAY_SEARCH_STEP)
        counts = [int(classify(np.full(A, d), session.baro_offset)[1].sum()) for d in delays]
        start = np.full(A, float(delays[int(np.argmax(counts))]))
    cls, rel = classify(start, session.baro_offset)
    t1 = time.perf_counter()
    imu = _lap_imu(session, log)
    result = _solve_lap_map(session, log, rel, imu)
    reclassified = False
    if learned is None and tun.reclassify_first_lap and result.converged:
        # nothing learned yet (the session's first lap): classify once more with this MAP's offsets
        # and barometer offset, and solve again from its trajectory — the classifier ↔ MAP
        # iteration of the thesis's outlook, where it helps most: the later laps' classifier has
        # learned offsets, the first lap's has none
        cls, rel = classify(offsets_of(result, rel)[0], result.baro_offset)
        result = _solve_again(session, log, imu, rel, result)
        reclassified = True
    classified = rel
    common = float(tun.offset_deviation_std) > 0
    strict = float(tun.strict_refine_threshold) if common else 0.0
    rel, result = refine_reliable(session, log, imu, classified, rel, result, strict or float(tun.refine_threshold),
                                  STRICT_REFINE_PASSES if strict else 1)
    dropped = int(classified.sum() - rel.sum())
    refined = rel
    outlier = float(tun.offset_outlier_threshold) if common else 0.0
    rel, result, outlier_anchors = drop_outlier_anchors(session, log, imu, rel, result, outlier)
    t2 = time.perf_counter()
    eta, e, map_diag = _errors_from_map(session, log, result)
    t3 = time.perf_counter()
    diag = {f"classifier_{k}": v for k, v in cls.diagnostics.items() if isinstance(v, (int, float))}
    diag["refine_dropped"] = dropped
    if outlier > 0:
        diag["outlier_anchors"] = outlier_anchors
        diag["outlier_dropped"] = int(refined.sum() - rel.sum())
    diag["reclassified"] = reclassified
    diag["vote_dropped"] = int(cls.reliable.sum() - (cls.reliable & rel).sum()) - int(classified.sum() - rel.sum())
    los = log.get("range_los")
    if los is not None and rel.any():
        diag["reliable_precision"] = float(np.mean(los[rel]))  # after the refinement
        diag["reliable_recall"] = float(np.mean(rel[los])) if los.any() else float("nan")
    diag.update(map_diag)
    offsets, n_rel = offsets_of(result, rel)
    weak = n_rel < min_offset_ranges
    diag["offsets_held"] = int(weak.sum()) if (not weak.all() or learned is not None) else 0
    for a, o in enumerate(offsets):
        diag[f"antenna_offset_{a}"] = float(o)  # what the session learns (identified_offsets)
    # (the classifier's own verdict, before the vote and the refinement, is in diagnostics as classifier_*)
    return RangeErrors(log["range_anchor"], eta, e, result.baro_offset, diag,
                       {"classifier": t1 - t0, "map": t2 - t1, "errors": t3 - t2}, trajectory=result, reliable=rel,
                       antenna_offset=offsets, baro_offset_std=result.baro_offset_std)


def ibe_pipeline(session, log) -> RangeErrors:
    """Chapter 5: the spline MAP over ALL ranges with a bias trajectory b_a(t) per anchor (a cubic
    B-spline in time with N_c = ``bias_control_points`` control points over the lap, started at
    zero), and the range errors (2-2) of every range from the MAP trajectory (not the smoother
    bias trajectories, which would hide the bias variance)."""
    import time

    t0 = time.perf_counter()
    result = _solve_lap_map(session, log, np.ones(log["range"].size, bool), _lap_imu(session, log),
                            bias_control_points=int(session.tuning.bias_control_points))
    t1 = time.perf_counter()
    eta, e, diag = _errors_from_map(session, log, result)
    t2 = time.perf_counter()
    return RangeErrors(log["range_anchor"], eta, e, result.baro_offset, diag,
                       {"map": t1 - t0, "errors": t2 - t1}, trajectory=result, baro_offset_std=result.baro_offset_std)


def ribe_const_pipeline(session, log) -> RangeErrors:
    """RIBE's errors replaced by their mean per anchor (a constant bias per anchor, F-4), and
    the variance filter fed each anchor's mean squared deviation from that mean (a constant
    variance per anchor: the thesis's F-4 keeps only the mean)."""
    errors = ribe_pipeline(session, log)
    e = errors.error.copy()
    sq = np.empty_like(e)
    # per anchor; TDOA range differences per pair of anchors (their errors' constant is c_B − c_A)
    group = errors.anchor if errors.reference is None else errors.anchor * (session.n_anchors + 1) + errors.reference
    for a in np.unique(group):
        sel = group == a
        e[sel] = e[sel].mean()
        sq[sel] = np.mean((errors.error[sel] - e[sel]) ** 2)
    errors.error = e
    errors.squared_residual = sq
    return errors


def warm_up() -> None:
    """Run every compiled kernel of the pipelines once on a tiny synthetic lap (4 anchors, 2 s of
    hovering): the MAP (uwb_ibe.offboard.spline_map.warm_up), the classifier and the path lookups. numba
    loads each kernel from its on-disk cache on the first call of a process (or compiles it, the
    first time on a machine); a server's workers pay that at start instead of a vehicle's first lap."""
    from uwb_ibe.offboard.classifier import classify_reliable
    from uwb_ibe.offboard.spline_map import warm_up as map_warm_up
    from uwb_ibe.protocol.path import ReferencePath

    map_warm_up()
    anchors = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 2.0], [4.0, 4.0, 0.0], [0.0, 4.0, 2.0]])
    t = np.arange(0.0, 2.0, 0.02)
    ra = np.arange(t.size) % 4
    p = np.array([2.0, 2.0, 1.0])
    classify_reliable(t, ra, np.linalg.norm(anchors[ra] - p, axis=1), anchors, 3, baro_time=t[::5],
                      baro_altitude=np.full(t[::5].size, 1.0), initial_position=np.tile(p, (t.size // 4, 1)),
                      velocity=np.zeros((t.size // 4, 3)))
    ReferencePath(np.array([[0.0, 0.0, 1.0], [4.0, 0.0, 1.0], [4.0, 4.0, 1.0], [0.0, 4.0, 1.0]])).closest(
        np.tile(p, (5, 1)))


PIPELINES = {"mc": mc_pipeline, "ribe-thesis": ribe_pipeline, "ribe": ribe_pipeline, "ribe-var": ribe_pipeline,
             "ribe-const": ribe_const_pipeline,
             "ibe": ibe_pipeline}
