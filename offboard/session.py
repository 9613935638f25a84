"""Per-vehicle session: the scenario geometry from ``hello``, the framework's pipeline, the RLS
filters and the last θ (protocol/README.md, section 6 "State machines").

``Session.process(log)`` turns one lap's ``iteration_log`` body into a ``bias_update`` body. It
never raises for a bad lap: a lap that cannot be used (missing data, NaNs, anchors out of range,
a pipeline that rejects it) gets ``status: "kept"`` with the previous θ and the reason; a θ that
comes out non-finite or outside the protocol's bounds (uwb_ibe.protocol.limits) is never pushed.
"""
from __future__ import annotations

import time

import numpy as np

from uwb_ibe.offboard.frameworks import PIPELINES, LapRejected
from uwb_ibe.offboard.holdout import compare_on_holdout, holdout_mask
from uwb_ibe.offboard.rls import BiasProfileFilter, DifferenceProfileFilter
from uwb_ibe.protocol.bias import make_parametrization
from uwb_ibe.protocol.frameworks import FRAMEWORKS, tdoa_refusal
from uwb_ibe.protocol.limits import MAX_ITERATION_JUMP, MAX_MAP_KNOTS
from uwb_ibe.protocol.tuning import MapTuning, TuningError, parse_tuning
from uwb_ibe.protocol.messages import ProtocolError, lap_span, validate_body
from uwb_ibe.protocol.path import ReferencePath
from uwb_ibe.protocol.ranging import TWR

__all__ = ["Session", "sorted_log"]

#: the streams of an iteration_log: its time field, then the fields sampled at those times
_STREAMS = (("imu_time", "accel", "gyro"), ("baro_time", "baro_altitude"),
            ("range_time", "range_anchor", "range", "range_reference", "range_los"))


def sorted_log(log: dict) -> dict:
    """``log`` with each sensor stream (IMU, barometer, ranges) in time order (a stable sort; a
    stream already in order is left as it is). A vehicle may send samples as they came off its
    buses; the pipeline's interpolation needs them sorted."""
    out = dict(log)
    for time_field, *fields in _STREAMS:
        t = log[time_field]
        if t.size > 1 and np.any(np.diff(t) < 0):
            order = np.argsort(t, kind="stable")
            for name in (time_field, *fields):
                if name in log:
                    out[name] = log[name][order]
    return out


def lap_baro_offset(log) -> float:
    """The lap's barometer offset as the onboard estimate sees it, m: mean(z_bar − p̂_z(t_bar))
    over the barometer samples (the onboard height interpolated at their times); nan without any."""
    if log["baro_time"].size == 0 or log["est_time"].size < 2:
        return float("nan")
    z = np.interp(log["baro_time"], log["est_time"], log["est_position"][:, 2])
    return float(np.mean(log["baro_altitude"] - z))


class Session:
    """State of one vehicle on the server."""

    def __init__(self, vehicle: str, hello: dict, token: str | None = None, owner: str | None = None):
        import secrets

        self.vehicle = vehicle
        #: the session token the welcome hands out: a vehicle resumes this session (hello.resume)
        #: and sends laps to it (iteration_log.session) only with it
        self.token = token or secrets.token_hex(16)
        #: the CURVE public key (Z85) of the client that opened it, None without CURVE: only that
        #: key may use the session
        self.owner = owner
        self.last_seen = time.time()  # s since the epoch: the last message of this session
        self.hello = {k: v for k, v in hello.items() if k != "resume"}
        hello = self.hello
        self.framework = hello["framework"]
        if self.framework not in PIPELINES:
            raise ProtocolError("unsupported", f"framework {self.framework!r} is not served "
                                               f"(this server runs: {', '.join(sorted(PIPELINES))})")
        try:  # the framework's typed tuning (uwb_ibe.protocol.tuning), validated in one place
            tuning = parse_tuning(FRAMEWORKS[self.framework].tuning, hello.get("tuning"))
        except TuningError as exc:
            raise ProtocolError("bad_field", f"hello.{exc} (framework {self.framework})") from None
        self.tuning = tuning
        #: the laps carry TDOA range differences (hello.ranging tdoa; uwb_ibe.protocol.ranging)
        self.tdoa = hello.get("ranging", "twr") == "tdoa"
        if self.tdoa and (refusal := tdoa_refusal(self.framework)):
            raise ProtocolError("unsupported", refusal)
        self.applies = FRAMEWORKS[self.framework].applies
        self.anchors = np.asarray(hello["anchors"], dtype=np.float64)
        try:
            self.path = ReferencePath(hello["waypoints"])
            self.parametrization = make_parametrization(hello["parametrization"], hello["n_basis"], self.path.length)
        except ValueError as exc:
            raise ProtocolError("bad_field", f"hello: {exc}") from None
        # made when first needed (``filter``): a hello answered by the socket loop never builds the
        # prior Π₀⁻¹ = UᵀU (seconds for N_b = 255 and n_prior_samples = 50,000; the pool's worker
        # builds it with the first lap). n_prior_samples 0: counted on the first lap.
        self._filter = None
        self.iteration = 0
        self.baro_offset = 0.0
        self.antenna_offset = None  # (A,) m, the offsets learned by the last lap's MAP (RIBE)
        self.profiles = None
        self.last_update = None
        self.last_errors = None  # the RangeErrors of the last processed lap (replay writes them)
        self.seq = 0

    @property
    def filter(self) -> BiasProfileFilter:
        """The RLS filters of the mean and variance profiles, made on first use."""
        if self._filter is None:
            self._filter = self._make_filter(self.tuning.n_prior_samples or 1)
        return self._filter

    @filter.setter
    def filter(self, value: BiasProfileFilter) -> None:
        self._filter = value

    def _make_filter(self, n_prior_samples: int) -> BiasProfileFilter:
        tuning = self.tuning
        return (DifferenceProfileFilter if self.tdoa else BiasProfileFilter)(self.parametrization, self.anchors.shape[0], forgetting=tuning.forgetting,
                                 prior_variance=tuning.prior_variance, n_prior_samples=int(n_prior_samples),
                                 variance_floor=tuning.variance_floor)

    def to_state(self) -> dict:
        """What ``uwb_ibe.offboard.state`` writes: enough to resume exactly where the session was."""
        state = {"token": self.token, "owner": self.owner, "vehicle": self.vehicle, "hello": self.hello,
                 "iteration": self.iteration,
                 "baro_offset": float(self.baro_offset),
                 "filter": self._filter.state() if self._filter is not None else None,
                 "last_update": self.last_update, "seq": self.seq}
        if self.antenna_offset is not None:
            state["antenna_offset"] = [float(o) for o in self.antenna_offset]
        return state

    @classmethod
    def from_state(cls, state: dict) -> "Session":
        """A session resumed from ``to_state()``; ValueError if the state does not fit its hello."""
        session = cls(state["vehicle"], state["hello"], token=state["token"], owner=state.get("owner"))
        session.last_seen = float(state.get("last_seen", session.last_seen))
        if state["filter"] is not None:
            session.filter.load_state(state["filter"])
        session.iteration = int(state["iteration"])
        session.baro_offset = float(state["baro_offset"])
        session.last_update = state["last_update"]
        session.seq = int(state.get("seq", 0))
        if state.get("antenna_offset") is not None:
            offsets = np.asarray(state["antenna_offset"], dtype=np.float64)
            if offsets.shape != (session.n_anchors,) or not np.all(np.isfinite(offsets)):
                raise ValueError(f"antenna_offset of shape {offsets.shape} does not fit {session.n_anchors} anchors")
            session.antenna_offset = offsets
        if session._filter is not None and session.filter.iterations:
            session.profiles = session.filter.profiles()
        return session

    @property
    def n_anchors(self) -> int:
        return int(self.anchors.shape[0])

    def next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def welcome_body(self) -> dict:
        body = {"session": self.token, "framework": self.framework, "iteration": self.iteration,
                "baro_offset": float(self.baro_offset)}
        if self.profiles is not None:
            body.update(self._theta_fields(self.profiles))
        return body

    def _theta_fields(self, profiles) -> dict:
        """The θ fields of a welcome/bias_update: those of ``profiles``, zeros if None."""
        shape = (self.n_anchors, self.parametrization.n_basis)
        return {"parametrization": self.parametrization.kind, "n_basis": self.parametrization.n_basis,
                "theta_mean": profiles.theta_mean.copy() if profiles is not None else np.zeros(shape),
                "theta_var": profiles.theta_var.copy() if profiles is not None else np.zeros(shape),
                "variance_floor": float(self.tuning.variance_floor)}

    def _current_theta(self) -> dict:
        return self._theta_fields(self.profiles)

    def _kept(self, iteration: int, reason: str, timings=None, diagnostics=None) -> dict:
        body = {"iteration": iteration, "status": "kept", "reason": reason, **self._current_theta(),
                "baro_offset": float(self.baro_offset)}
        if timings:
            body["timings"] = timings
        if diagnostics:
            body["diagnostics"] = diagnostics
        return body

    def _holdout(self, errors, range_time):
        """The held-out check (uwb_ibe.offboard.holdout) of this lap's update, or None when off."""
        held = holdout_mask(range_time, float(self.tuning.holdout_share))
        if "mean" not in self.applies or held.sum() < 10 or (~held).sum() < 10:
            return None
        previous = self.filter.state()
        sq = errors.squared_residual
        ref = errors.reference
        try:
            candidate = self.filter.update(errors.anchor[~held], errors.eta[~held], errors.error[~held],
                                           None if sq is None else sq[~held], reference=ref if ref is None else ref[~held])
        except np.linalg.LinAlgError:
            return None  # a weak prior (small n_prior_samples) leaves the held-out blocks' η undetermined
        finally:
            self.filter.restore(previous)
        return compare_on_holdout(candidate, self.profiles, errors.anchor[held], errors.eta[held], errors.error[held],
                                  None if ref is None else ref[held])

    def _check_log(self, log: dict) -> str | None:
        """A reason why the lap cannot be used, or None."""
        if log["range"].size == 0:
            return "the lap has no range measurements"
        if log["est_time"].size < 2:
            return "the lap has fewer than 2 estimator samples"
        for name, value in log.items():
            if isinstance(value, np.ndarray) and value.dtype.kind == "f" and not np.all(np.isfinite(value)):
                return f"{name} contains non-finite values (NaN or inf)"
        if log["range_anchor"].min() < 0 or log["range_anchor"].max() >= self.n_anchors:
            return f"range_anchor holds indices outside 0..{self.n_anchors - 1}"
        if "range_reference" in log:
            ref = log["range_reference"]
            if ref.min() < TWR or ref.max() >= self.n_anchors:
                return f"range_reference holds indices outside -1..{self.n_anchors - 1}"
            if np.any(ref == log["range_anchor"]):
                return "range_reference equals range_anchor in a row (a difference of an anchor with itself)"
            if np.any(ref >= 0) != self.tdoa or np.any(ref < 0) == self.tdoa:
                return (f"the session's hello said ranging {'tdoa' if self.tdoa else 'twr'}, the lap holds "
                        f"{'two-way ranges' if self.tdoa else 'TDOA range differences'}")
        elif self.tdoa:
            return "the session's hello said ranging tdoa, the lap has no range_reference"
        if np.any(np.diff(log["est_time"]) <= 0):
            return "est_time is not strictly increasing"
        if isinstance(self.tuning, MapTuning):  # the spline MAP integrates the IMU and needs a height reference
            if log["imu_time"].size < 2:
                return f"the lap has {log['imu_time'].size} IMU samples; the {self.framework} MAP needs at least 2"
            if log["baro_time"].size == 0 and not self.tdoa:
                return f"the lap has no barometer samples; the {self.framework} MAP needs them for its height"
        return None

    def check_limits(self, log: dict) -> None:
        """ProtocolError bad_field for a lap the server will not take at all (uwb_ibe.protocol.limits):
        an implausible jump of the lap index, or more MAP knots than MAX_MAP_KNOTS."""
        j = int(log["iteration"])
        if self.last_update is not None and j > self.iteration + MAX_ITERATION_JUMP:
            raise ProtocolError("bad_field", f"iteration_log.iteration {j} skips more than {MAX_ITERATION_JUMP} laps "
                                             f"ahead of the session's last lap {self.iteration}")
        if isinstance(self.tuning, MapTuning):
            span = lap_span(log)
            if span / self.tuning.knot_spacing > MAX_MAP_KNOTS:
                raise ProtocolError("bad_field", f"iteration_log spans {span:.3f} s: with knot_spacing "
                                                 f"{self.tuning.knot_spacing:g} s its MAP would have "
                                                 f"{span / self.tuning.knot_spacing:.0f} knots, more than the limit "
                                                 f"of {MAX_MAP_KNOTS}")

    def process(self, log: dict) -> dict:
        """One lap's iteration_log body → bias_update body (see module doc). ProtocolError
        (bad_field) for a lap beyond the limits (``check_limits``), before any work."""
        j = int(log["iteration"])
        self.last_errors = None
        if self.last_update is not None and j <= self.iteration:
            return self.last_update  # a re-sent lap: answer it again, do not learn it twice
        self.check_limits(log)
        t0 = time.perf_counter()
        reason = self._check_log(log)
        if reason is not None:
            return self._kept(j, reason)
        log = sorted_log(log)
        if self.last_update is None:
            # nothing learned yet: start from the lap's own barometer offset — the mean of the
            # barometer less the onboard height, the offset the onboard trajectory the MAP starts
            # from agrees with (a barometer reads altitude above sea level; the thesis's o_bar
            # starts at 0) — else the vehicle's (the log's baro_offset). From the vehicle's zeroing
            # instead, a first-lap MAP can settle in another local optimum of its offsets, and a
            # lap boundary a few ms apart can decide which.
            seed = lap_baro_offset(log)
            if np.isfinite(seed):
                self.baro_offset = seed
            elif np.isfinite(log.get("baro_offset", np.nan)):
                self.baro_offset = float(log["baro_offset"])
        try:
            errors = PIPELINES[self.framework](self, log)
        except LapRejected as exc:
            return self._kept(j, str(exc), diagnostics=exc.diagnostics)
        t1 = time.perf_counter()
        self.last_errors = errors
        if not (np.all(np.isfinite(errors.error)) and np.all(np.isfinite(errors.eta))):
            return self._kept(j, "the pipeline produced non-finite range errors")
        diagnostics = {"n_range": int(errors.error.size),
                       "mean_abs_range_error": float(np.mean(np.abs(errors.error)))}
        diagnostics.update(errors.diagnostics)
        if self.filter.iterations == 0 and not self.tuning.n_prior_samples:
            # N_sub counted on the first lap: its ranges per anchor (median over the anchors)
            heard = errors.anchor if errors.reference is None else np.concatenate([errors.anchor, errors.reference])
            counted = max(1, int(np.median(np.bincount(heard, minlength=self.n_anchors))))
            self.filter = self._make_filter(counted)
            diagnostics["n_prior_samples"] = counted
        verdict = self._holdout(errors, log["range_time"])
        if verdict is not None:
            diagnostics.update(verdict.diagnostics())
            if verdict.worse:
                return self._kept(j, f"the new θ predicts the held-out ranges worse than the current one "
                                     f"(rms {np.sqrt(verdict.score_new):.3f} m against {np.sqrt(verdict.score_current):.3f} m)",
                                     diagnostics=diagnostics)
        previous = self.filter.state()
        profiles = self.filter.update(errors.anchor, errors.eta, errors.error, errors.squared_residual,
                                      reference=errors.reference)
        t2 = time.perf_counter()
        if not (np.all(np.isfinite(profiles.theta_mean)) and np.all(np.isfinite(profiles.theta_var))
                and np.isfinite(errors.baro_offset)):
            self.filter.load_state(previous)
            return self._kept(j, "the RLS update produced a non-finite θ; the update was undone")
        try:   # what the vehicle would refuse (uwb_ibe.protocol.limits) is never sent
            validate_body("bias_update", {"iteration": j, "status": "updated", **self._theta_fields(profiles),
                                          "baro_offset": float(errors.baro_offset)})
        except ProtocolError as exc:
            self.filter.load_state(previous)
            return self._kept(j, f"the new θ is outside the protocol's bounds ({exc.reason}); the update was undone",
                              diagnostics=diagnostics)
        self.profiles = profiles
        self.baro_offset = float(errors.baro_offset)
        if errors.antenna_offset is not None and np.all(np.isfinite(errors.antenna_offset)):
            self.antenna_offset = np.asarray(errors.antenna_offset, dtype=np.float64).copy()
        self.iteration = j
        timings = {**errors.timings, "pipeline": t1 - t0, "rls": t2 - t1, "total": time.perf_counter() - t0}
        body = {"iteration": j, "status": "updated", **self._theta_fields(profiles),
                "baro_offset": self.baro_offset, "timings": timings}
        if np.isfinite(errors.baro_offset_std):
            body["baro_offset_std"] = float(errors.baro_offset_std)
        body["diagnostics"] = diagnostics
        self.last_update = body
        return body
