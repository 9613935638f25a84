"""Calibration of the simulator against a real arena: the error statistics of a flight's logs.

``flight_statistics(logs, anchor_positions)`` computes, from lap logs that carry the truth
(``true_position``, ``true_velocity``, ``true_quaternion``; every simulated flight's do), the
statistics of the table in sim/README.md "Calibration": per-anchor constant offsets, the LOS and
obstructed anchors' error distributions, the pooled distribution, the spatial repeatability of the
errors (pairs of ranges to one anchor taken close in space and far apart in time), the range
rate, the barometer's offset, noise and drift, and the accelerometer's bias and filtering.
``REAL_ARENA`` holds the bands a realistic scenario must fall in, from a real two-way-ranging
flight through obstacles, with the reason for each band's width; ``check`` compares.

The range error is e = z − ‖p_a − p(t)‖ with the true tag position p at the range's time (m).
An anchor is *line of sight* when at least 95 % of its ranges were in LOS (the simulator's flag
``range_los``), *obstructed* when at least 20 % were not, *partly blocked* in between. A real
log has no such flag: there a range counts as NLOS when it lies more than 0.15 m from its
anchor's median error.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uwb_ibe.protocol.rotation import GRAVITY, matrix_from_quat

__all__ = ["RangeErrorSample", "range_error_sample", "flight_statistics", "pair_correlation", "Band",
           "REAL_ARENA", "check", "skewness"]

LOS_ANCHOR_SHARE = 0.95       # share of LOS ranges for a line-of-sight anchor
OBSTRUCTED_SHARE = 0.20       # share of NLOS ranges for an obstructed anchor
PAIR_DISTANCE = 0.10          # m, the pair statistic's "taken ≤ 10 cm apart"
PAIR_TIME = 5.0               # s, "≥ 5 s apart"
LARGE_ERROR = 0.30            # m, the "|e − median| > 0.3 m" share
NLOS_PROXY = 0.15             # m: without LOS flags, |e − median| above this counts as NLOS


@dataclass
class RangeErrorSample:
    """All ranges of a flight: time (M,) s, anchor (M,) int, error (M,) m, los (M,) bool,
    position (M, 3) m (true tag position at the range); has_los: whether the logs carried LOS
    flags (a simulated flight's do; a real log's do not, and ``los`` is then all True)."""

    time: np.ndarray
    anchor: np.ndarray
    error: np.ndarray
    los: np.ndarray
    position: np.ndarray
    has_los: bool = True


def _cat(logs, key, shape=(0,), dtype=np.float64):
    parts = [np.asarray(log[key]) for log in logs if key in log]
    return np.concatenate(parts) if parts else np.zeros(shape, dtype=dtype)


def range_error_sample(logs, anchor_positions) -> RangeErrorSample:
    """The range errors of lap logs with truth (see module doc); anchor_positions (A, 3) m."""
    t = _cat(logs, "range_time")
    anchor = _cat(logs, "range_anchor", dtype=np.int64).astype(np.int64)
    z = _cat(logs, "range")
    est_t = _cat(logs, "est_time")
    truth = _cat(logs, "true_position", (0, 3))
    if truth.shape[0] != est_t.shape[0] or truth.shape[0] < 2:
        raise ValueError("the logs carry no ground truth (true_position at every est_time)")
    p = np.stack([np.interp(t, est_t, truth[:, k]) for k in range(3)], axis=1)
    d = np.asarray(anchor_positions, dtype=np.float64)[anchor] - p
    e = z - np.sqrt(np.einsum("ij,ij->i", d, d))
    has_los = all("range_los" in g for g in logs)
    los = _cat(logs, "range_los", dtype=bool).astype(bool) if has_los else np.ones(t.shape, dtype=bool)
    return RangeErrorSample(t, anchor, e, los, p, has_los)


def skewness(x) -> float:
    """Sample skewness m₃ / m₂^{3/2} of x (M,)."""
    x = np.asarray(x, dtype=np.float64)
    c = x - x.mean()
    m2 = np.mean(c * c)
    return float(np.mean(c ** 3) / m2 ** 1.5) if m2 > 0 else 0.0


def _pairs(position, time, max_distance: float = PAIR_DISTANCE, min_time: float = PAIR_TIME) -> np.ndarray:
    """(P, 2) index pairs of the ranges taken at most ``max_distance`` m apart and at least
    ``min_time`` s apart (a k-d tree, scipy; each unordered pair once)."""
    from scipy.spatial import cKDTree

    pairs = cKDTree(position).query_pairs(max_distance, output_type="ndarray")
    if pairs.size == 0:
        return pairs.reshape(0, 2)
    return pairs[np.abs(time[pairs[:, 0]] - time[pairs[:, 1]]) >= min_time]


def _symmetric_corr(x, y):
    """Pearson correlation over the pairs in both orders ((x, y) and (y, x))."""
    return float(np.corrcoef(np.concatenate([x, y]), np.concatenate([y, x]))[0, 1])


def pair_correlation(position, time, error, max_distance: float = PAIR_DISTANCE, min_time: float = PAIR_TIME):
    """Pearson correlation of the errors of all pairs of ranges taken at most ``max_distance`` m
    apart and at least ``min_time`` s apart, and the number of pairs ((nan, P) with fewer than 3).

    position (M, 3) m, time (M,) s, error (M,) m (one anchor's, its mean removed by the caller
    when pooling). The correlation is symmetric over the pair's order."""
    pairs = _pairs(position, time, max_distance, min_time)
    if pairs.shape[0] < 3:
        return float("nan"), int(pairs.shape[0])
    return _symmetric_corr(error[pairs[:, 0]], error[pairs[:, 1]]), int(pairs.shape[0])


def _barometer(logs):
    """(offset mean m, white-noise std m, RMS change of the 5-s mean offset over 60 s m | nan)."""
    bt, bz = _cat(logs, "baro_time"), _cat(logs, "baro_altitude")
    est_t, truth = _cat(logs, "est_time"), _cat(logs, "true_position", (0, 3))
    if bt.size < 10:
        return float("nan"), float("nan"), float("nan")
    offset = bz - np.interp(bt, est_t, truth[:, 2])
    noise = float(np.std(np.diff(offset)) / np.sqrt(2.0))  # white part: drift is negligible per sample
    rate = 1.0 / np.median(np.diff(bt))
    w = max(1, int(round(5.0 * rate)))
    smooth = np.convolve(offset, np.ones(w) / w, mode="valid")
    lag = int(round(60.0 * rate))
    drift = float(np.sqrt(np.mean((smooth[lag:] - smooth[:-lag]) ** 2))) if smooth.size > lag else float("nan")
    return float(np.mean(offset)), noise, drift


def _accelerometer(logs):
    """(bias norm m/s², lag-1 autocorrelation of the noise): the bias is the mean of the measured
    minus the true specific force Rᵀ(v̇ − g) (v̇ by differences of the true velocity at the
    estimator rate, IMU samples averaged over each estimator period); the noise's lag-1
    autocorrelation ρ from consecutive IMU samples, ρ = 1 + 2 corr(Δfₖ, Δfₖ₊₁) (0 for white
    noise, → 1 for a low-passed one)."""
    biases, rhos = [], []
    for log in logs:
        if "true_velocity" not in log or log["accel"].shape[0] < 20:
            continue
        t, v = np.asarray(log["est_time"]), np.asarray(log["true_velocity"])
        R = matrix_from_quat(np.asarray(log["true_quaternion"]))
        acc = np.gradient(v, t, axis=0)
        f_true = np.einsum("kji,kj->ki", R, acc - np.asarray(GRAVITY))  # Rᵀ(v̇ − g), body frame
        imu_t, f = np.asarray(log["imu_time"]), np.asarray(log["accel"])
        # the mean IMU sample of each estimator period (k-1, k]
        idx = np.searchsorted(t, imu_t, side="left")
        ok = (idx > 0) & (idx < t.size)
        counts = np.bincount(idx[ok], minlength=t.size)
        sums = np.stack([np.bincount(idx[ok], f[ok, k], minlength=t.size) for k in range(3)], axis=1)
        have = counts > 0
        have[[0, -1]] = False
        biases.append((sums[have] / counts[have, None] - f_true[have]))
        d = np.diff(f[:, 2])
        rhos.append(1.0 + 2.0 * np.corrcoef(d[:-1], d[1:])[0, 1])
    if not biases:
        return float("nan"), float("nan")
    return float(np.linalg.norm(np.concatenate(biases).mean(axis=0))), float(np.mean(rhos))


def flight_statistics(logs, anchor_positions) -> dict:
    """Every statistic of the calibration table (sim/README.md) from lap logs with truth.

    Returns a dict of scalars and per-anchor lists; ``anchors`` gives each anchor's class
    ("los", "partly", "obstructed")."""
    s = range_error_sample(logs, anchor_positions)
    A = int(np.asarray(anchor_positions).shape[0])
    duration = float(_cat(logs, "est_time")[-1] - _cat(logs, "est_time")[0])
    per = []
    centred = np.empty_like(s.error)
    for a in range(A):
        m = s.anchor == a
        e = s.error[m]
        if e.size < 10:
            per.append(None)
            continue
        centred[m] = e - e.mean()
        if s.has_los:
            nlos_share = float(1.0 - s.los[m].mean())
        else:  # a real log: the share of ranges far from the anchor's median stands in for NLOS
            nlos_share = float(np.mean(np.abs(e - np.median(e)) > NLOS_PROXY))
        cls = "los" if nlos_share <= 1.0 - LOS_ANCHOR_SHARE else ("obstructed" if nlos_share >= OBSTRUCTED_SHARE else "partly")
        med = float(np.median(e))
        corr, n_pairs = pair_correlation(s.position[m], s.time[m], e - e.mean())
        per.append({"anchor": a, "class": cls, "n": int(e.size), "rate_hz": e.size / duration,
                    "mean": float(e.mean()), "std": float(e.std()), "skew": skewness(e),
                    "p5_med": float(np.percentile(e, 5) - med), "p95_med": float(np.percentile(e, 95) - med),
                    "p99_mean": float(np.percentile(e, 99) - e.mean()),
                    "large_share": float(np.mean(np.abs(e - med) > LARGE_ERROR)),
                    "pair_corr": corr, "pairs": n_pairs, "nlos_share": nlos_share})
    per = [p for p in per if p is not None]
    used = np.isin(s.anchor, [p["anchor"] for p in per])
    pooled = centred[used]
    pooled_corr, _ = pair_correlation_pooled(s, centred, used)
    baro_offset, baro_noise, baro_drift = _barometer(logs)
    accel_bias, accel_rho = _accelerometer(logs)
    return {"anchors": per, "duration_s": duration,
            "pooled_std": float(pooled.std()), "pooled_skew": skewness(pooled),
            "pooled_p99": float(np.percentile(pooled, 99)), "pooled_pair_corr": pooled_corr,
            "baro_offset": baro_offset, "baro_noise": baro_noise, "baro_drift_60s": baro_drift,
            "accel_bias": accel_bias, "accel_noise_rho": accel_rho}


def pair_correlation_pooled(sample: RangeErrorSample, centred, used):
    """The pair correlation over all anchors' pairs, each anchor's mean removed (pairs are
    within one anchor only): one pass per anchor, the pairs pooled."""
    xs, ys = [], []
    for a in np.unique(sample.anchor[used]):
        m = np.flatnonzero(sample.anchor == a)
        pairs = _pairs(sample.position[m], sample.time[m])
        e = centred[m]
        xs.append(e[pairs[:, 0]])
        ys.append(e[pairs[:, 1]])
    n = sum(x.size for x in xs)
    if n == 0:
        return float("nan"), 0
    return _symmetric_corr(np.concatenate(xs), np.concatenate(ys)), int(n)


# ------------------------------------------------------------------------------------ targets
@dataclass(frozen=True)
class Band:
    """A calibration row: what is measured, the real flight's value (text), the accepted
    [low, high] band and why it is that wide."""

    row: str
    real: str
    low: float
    high: float
    why: str

    def holds(self, value) -> bool:
        """Whether ``value`` lies in [low, high] (NaN never does; +inf does where high is +inf)."""
        return bool(not np.isnan(value) and self.low <= value <= self.high)


_ONE_FLIGHT = "one hand-flown flight of 3 loops: a single value, accepted within about ±50 %"
#: The real arena's statistics (two-way ranging to 8 anchors through obstacles, IMU 1 kHz,
#: barometer 50 Hz, motion-capture truth, 3 loops) and the band each simulated statistic must
#: fall in. Keys are those of ``rows``.
REAL_ARENA = {
    "offset_each": Band("constant offset per anchor (each anchor's mean error), m", "−0.02 … −0.31",
                        -0.35, 0.0, "the real range, widened by the NLOS bias's own mean on obstructed anchors"),
    "offset_mean": Band("mean of the anchors' offsets, m", "−0.21", -0.28, -0.14, _ONE_FLIGHT),
    "los_std": Band("line-of-sight anchor: std, m", "0.04–0.08", 0.04, 0.08, "the real range"),
    "los_skew": Band("line-of-sight anchor: skew", "+1.5 … +4.6", 1.5, 4.6, "the real range"),
    "obstructed_p5": Band("most obstructed anchor: p5 − median, m", "−0.55", -0.6, -0.2,
                          "errors of both signs, about as far below the median as the real"),
    "obstructed_p95": Band("most obstructed anchor: p95 − median, m", "+0.43", 0.2, 0.5,
                           "about as far above the median as the real, not much further"),
    "obstructed_p99": Band("obstructed anchor: p99 − mean, m (worst)", "up to +1.58", 0.5, 1.6,
                           "the real worst, accepted from about a third of it"),
    "large_share": Band("share with |e − median| > 0.3 m, worst anchor", "0.43", 0.25, 0.6, _ONE_FLIGHT),
    "pooled_std": Band("pooled (each anchor's mean removed): std, m", "0.19", 0.12, 0.26, _ONE_FLIGHT),
    "pooled_skew": Band("pooled: skew", "+5.3", 2.5, 8.0, _ONE_FLIGHT),
    "pooled_p99": Band("pooled: p99, m", "+0.55", 0.35, 0.8, _ONE_FLIGHT),
    "pair_pooled": Band("spatial repeatability, pooled (pairs ≤ 10 cm, ≥ 5 s apart)", "0.24", 0.1, 0.4,
                        "one flight flown by hand, laps 0.1–0.5 m apart: a repeatable part is there, weaker than Fig. 2-2's"),
    "pair_obstructed": Band("spatial repeatability, worst-blocked anchors (each)", "0.17–0.25", 0.05, 0.4,
                            "the real range, widened for the few pairs per anchor"),
    "pair_partly": Band("spatial repeatability, partly blocked anchors (each)", "0.6–0.76", 0.45, 0.9,
                        "the real range, widened for the few pairs per anchor"),
    "range_rate": Band("ranges per anchor per second (each)", "~10", 7.0, 13.0, "about 10"),
    "baro_offset": Band("barometer offset (altitude above sea level), m", "~190", 100.0, 400.0,
                        "an altitude above sea level, not near 0"),
    "baro_noise": Band("barometer white noise, m", "~0.13", 0.08, 0.2, _ONE_FLIGHT),
    "baro_drift": Band("barometer offset change in a minute (RMS of the 5-s mean), m", "0.3", 0.08, 0.8,
                       "a random walk's change over one minute of one flight varies by a factor of 3 either way"),
    "accel_bias": Band("accelerometer bias, m/s² (norm)", "0.05–0.1", 0.03, 0.15,
                       "the real range, widened for the bias's random walk over a flight"),
    "accel_rho": Band("accelerometer noise lag-1 autocorrelation (low-pass: > 0.3)", "low-pass filtered",
                      0.3, 0.99, "filtered noise is correlated sample to sample; white noise gives 0"),
    "robust_vs_base": Band("behaviour: robust (thesis settings) against base, position error", "+96 % (worse)",
                           0.0, np.inf, "the acceptance: not better than base"),
    "const_vs_base": Band("behaviour: base with the true constant offsets and variances", "−47 %",
                          -60.0, -30.0, "the acceptance: 30–60 % lower"),
}


def rows(stats: dict) -> dict:
    """{key of REAL_ARENA: list of the simulated values it is checked on} from flight_statistics
    (one value for a flight-wide statistic, one per anchor of the class for a per-anchor one;
    an empty list where the flight has no anchor of that class)."""
    per = stats["anchors"]
    los = [p for p in per if p["class"] == "los"]
    obs = [p for p in per if p["class"] == "obstructed"]
    partly = [p for p in per if p["class"] == "partly"]
    worst = max(obs, key=lambda p: (p["nlos_share"], p["std"])) if obs else None  # the most obstructed
    return {
        "offset_each": [p["mean"] for p in per],
        "offset_mean": [float(np.mean([p["mean"] for p in per]))],
        "los_std": [p["std"] for p in los],
        "los_skew": [p["skew"] for p in los],
        "obstructed_p5": [worst["p5_med"]] if worst else [],
        "obstructed_p95": [worst["p95_med"]] if worst else [],
        "obstructed_p99": [max(p["p99_mean"] for p in obs)] if obs else [],
        "large_share": [max(p["large_share"] for p in per)],
        "pooled_std": [stats["pooled_std"]],
        "pooled_skew": [stats["pooled_skew"]],
        "pooled_p99": [stats["pooled_p99"]],
        "pair_pooled": [stats["pooled_pair_corr"]],
        "pair_obstructed": [p["pair_corr"] for p in obs],
        "pair_partly": [p["pair_corr"] for p in partly],
        "range_rate": [p["rate_hz"] for p in per],
        "baro_offset": [stats["baro_offset"]],
        "baro_noise": [stats["baro_noise"]],
        "baro_drift": [stats["baro_drift_60s"]],
        "accel_bias": [stats["accel_bias"]],
        "accel_rho": [stats["accel_noise_rho"]],
    }


def check(values: dict) -> dict:
    """{key: (values, holds)} for every key of ``values`` in REAL_ARENA: holds when every value is
    inside the band (a row with no value, e.g. no partly blocked anchor, does not hold)."""
    return {k: (v, bool(v) and all(REAL_ARENA[k].holds(x) for x in v)) for k, v in values.items()}
