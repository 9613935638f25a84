"""The vehicle runner: the onboard program, whatever feeds it sensors.

``VehicleRunner`` is everything the vehicle does at the estimator rate and at each lap's end:

* per period (``step``): the estimator it was given (EKF prediction with the period's IMU
  samples, barometer and UWB range updates), the path-following controller (on the estimate, or
  on the true state for a framework whose ``ground_truth`` is ``"state"``), the lap log and lap
  detection on the controller's unwrapped path variable η;
* per lap (``run``): the lap's ``iteration_log``, written to disk (``writer``) and sent over the
  link; the θ and barometer offset of the reply applied to the estimator — only the profiles the
  framework applies (``uwb_ibe.protocol.frameworks``). ``lockstep`` waits for θ(j) at lap j's end;
  ``realtime`` polls the link every period and never waits.

It takes its parts instead of building them: ``run(source, laps)`` with any sensor source
(``uwb_ibe.onboard.sources``: the simulator through the CLI's wiring, a recorded flight, a real vehicle's
drivers). A source may also offer ``advance(runner, command, steps, lap_start)``: fly whole
periods of this runner itself — its sensors and ``step``'s arithmetic, the state left in the
runner's objects as ``step`` would leave it — returning after a lap's last period (finished or
timed out) and after any period at which the sanity check (``sanity_code``, when the count of
periods, ``steps`` before the call, reaches a multiple of DIVERGENCE_CHECK_STEPS) fails; it
returns (periods, time s, last ControlCommand, lap finished, truth), or None where it cannot
now; the runner then calls ``next_step`` and ``step`` as for any source. The simulator's
compiled closed loop does (``uwb_ibe.fast_loop``; its test flies both ways and compares the
flights bit for bit): it chains ``runner_period``, this runner's period compiled on
``RunnerArrays`` (``compiled_arrays``; both in ``uwb_ibe.onboard.runner_kernels``), with the estimator's
and controller's kernels; lap detection (``lap_step``) and the sanity check (``sanity_code``) are
the same kernels in ``step`` and ``run``.

Evaluation against ground truth is not the vehicle's job: ``on_lap_log`` hands each finished
lap's log to whoever evaluates it.
"""
from __future__ import annotations

import gc
import logging
from collections import deque
import math
import time as _time
from dataclasses import dataclass, field

import numpy as np

from uwb_ibe.onboard.controller import PathFollowingController
from uwb_ibe.onboard.link import mask_profiles, profiles_from_update
from uwb_ibe.onboard.logger import IterationLogger
from uwb_ibe.onboard.runner_kernels import (DIVERGENCE_CHECK_STEPS, INNOVATION_LIMIT_M, INNOVATION_WINDOW, OFF_PATH,
                                    RANGES_DISAGREE, SANE, RunnerArrays, imu_mean, lap_step, sanity_code)
from uwb_ibe.protocol.ranging import TWR
from uwb_ibe.protocol.frameworks import get_framework
from uwb_ibe.protocol.rotation import matrix_from_quat

__all__ = ["VehicleRunner", "RunResult", "FlightDiverged", "DEFAULT_CONTROL_PERIOD"]

logger = logging.getLogger(__name__)

DEFAULT_CONTROL_PERIOD = 1.0 / 200.0   # s, the thesis's 200 Hz estimator and controller
LAP_TIMEOUT_FACTOR = 3.0               # a lap longer than this × L / η̇_ref is ended as not completed


class FlightDiverged(RuntimeError):
    """The estimate became non-finite or the vehicle (or its estimate) left the arena.
    ``iterations``: the rows of the laps completed before (set by ``VehicleRunner.run``)."""

    iterations: list = []


@dataclass
class RunResult:
    """Per-lap rows (dicts, as in metrics.json), simulated/flown time s (the source's clock from
    the first period's start), wall time s, wall seconds per part (``timing``), and the bias
    profiles the last lap was flown with (None: none)."""

    iterations: list = field(default_factory=list)
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    timing: dict = field(default_factory=dict)
    bias: object = None


def offboard_summary(body: dict) -> dict:
    """The scalar part of a bias_update for a metrics row: status, reason, diagnostics, timings."""
    return {"status": body["status"], **({"reason": body["reason"]} if "reason" in body else {}),
            **{k: v for k, v in body.get("diagnostics", {}).items() if isinstance(v, (int, float, str, bool))},
            **{f"time_{k}": v for k, v in body.get("timings", {}).items()}}


class VehicleRunner:
    """The onboard program of one vehicle (see the module doc).

    path: uwb_ibe.protocol.path.ReferencePath. estimator: an OnlineEstimator-like object (``predict``,
    ``update_baro``, ``update_range``, ``p``, ``v``, ``R``, ``eta``, ``bias``, ``baro_offset``),
    constructed once by the caller (``uwb_ibe.onboard.estimators.make_estimator``). controller: a
    PathFollowingController or None (one on the estimator's η with default gains). framework: the
    registry name. link: None, an ``uwb_ibe.onboard.link.LinkClient`` or a stand-in with its interface
    (``connect``/``end_of_lap``, and ``start``/``poll`` for ``mode == "realtime"``). writer: None
    or a ``uwb_ibe.protocol.logfiles.LapLogWriter`` (``--save-logs``; the caller writes the hello).
    control_period: nominal estimator period, s. initial_bias: BiasProfiles the vehicle starts
    with (the oracle's true profile), applied as the framework applies profiles.
    baro_zero_samples: 0 (the thesis: the barometer offset o_bar starts at 0 and is learned
    offboard) or N: the vehicle zeroes its barometer — the first N finite readings are not fused;
    their mean minus the initial height estimate becomes the onboard offset (a real barometer
    reads altitude above sea level).
    """

    def __init__(self, path, estimator, controller=None, *, framework: str = "base", link=None, writer=None,
                 control_period: float = DEFAULT_CONTROL_PERIOD, initial_bias=None,
                 lap_timeout_factor: float = LAP_TIMEOUT_FACTOR, baro_zero_samples: int = 0):
        self.path = path
        self.estimator = estimator
        self.controller = controller or PathFollowingController(path, eta=estimator.eta)
        self.framework = get_framework(framework)
        if self.framework.needs_server and link is None:
            raise ValueError(f"framework {framework!r} learns offboard: it needs a link to a server")
        self.link = link
        self.realtime = link is not None and getattr(link, "mode", "lockstep") == "realtime"
        self.writer = writer
        self.dt = float(control_period)
        self.control_on_truth = self.framework.ground_truth == "state"
        self.lap_timeout_s = lap_timeout_factor * path.length / self.controller.config.reference_speed
        self.logger = IterationLogger()
        if initial_bias is not None:
            estimator.bias = mask_profiles(initial_bias, self.framework.applies)
        eta = estimator.eta
        L = path.length
        self._eta_unwrapped = eta if eta < 0.5 * L else eta - L
        self._eta_prev = eta
        self.laps_completed = 0
        self.theta_iteration = 0          # lap whose θ the vehicle flies with (0: none)
        self._last_imu = (np.zeros(3), np.zeros(3))
        self._n_anchors = int(np.asarray(estimator.anchors).shape[0])
        if baro_zero_samples < 0:
            raise ValueError(f"baro_zero_samples must be >= 0, got {baro_zero_samples}")
        self._baro_zero_left = int(baro_zero_samples)
        self._baro_zero_readings = []
        self._baro_zero_height = float(estimator.p[2])
        # how well the onboard barometer offset is supported: its variance when it was set, m², and
        # when (apply_update); inf until the vehicle has an offset of its own (the thesis: 0, learned offboard)
        self._baro_offset_var = math.inf
        self._baro_offset_set_at = 0.0
        self._now = 0.0
        #: server barometer offsets not applied because the vehicle's own was better supported
        self.baro_offsets_refused = 0
        #: updates whose θ did not fit this vehicle (shape, parametrization), not applied
        self.theta_refused = 0
        self._far = deque(maxlen=INNOVATION_WINDOW)  # the last ranges: did each disagree with the estimate?
        #: samples not used because they were non-finite (or a range of an unknown anchor); each
        #: lap's row counts its own as ``skipped_samples``
        self.skipped_samples = 0
        self._skipped_before = 0
        #: wall seconds in the source (sensors, and in simulation the dynamics), the estimator,
        #: the controller and the lap log
        self.timing = {"source": 0.0, "estimator": 0.0, "controller": 0.0, "logger": 0.0}

    # ------------------------------------------------------------------ one period
    def step(self, s):
        """One estimator period with the samples of ``s`` (uwb_ibe.onboard.sources.SensorStep).
        Returns (ControlCommand, lap_finished: bool)."""
        est = self.estimator
        log = self.logger
        t0 = _time.perf_counter()
        acc = gyr = None
        n = s.accel.shape[0]
        if n:
            # the period's mean IMU reading (numpy's mean over the rows, bit for bit)
            acc, gyr = np.empty(3), np.empty(3)
            if imu_mean(s.accel, s.gyro, acc, gyr):
                self._last_imu = (acc, gyr)
            else:  # a non-finite IMU sample: the period is flown on the last good reading
                self.skipped_samples += 1
                acc = None
        if acc is None:  # no (usable) IMU sample this period: hold the last reading
            acc, gyr = self._last_imu
        est.predict(acc, gyr, self.dt if s.dt is None else s.dt)
        self._now = s.time
        for _, altitude in s.baro:
            if not math.isfinite(altitude):
                self.skipped_samples += 1
            elif self._baro_zero_left:
                self._zero_barometer(altitude)
            else:
                est.update_baro(altitude)
        for r in s.ranges:
            reference = r[4] if len(r) > 4 else TWR
            if math.isfinite(r[2]) and 0 <= r[1] < self._n_anchors and reference < self._n_anchors and reference != r[1]:
                # a two-way range as the estimators take it; a TDOA difference with its reference anchor
                innovation = (est.update_range(r[1], r[2]) if reference < 0
                              else est.update_range(r[1], r[2], reference))
                self._far.append(innovation is not None and abs(innovation) > INNOVATION_LIMIT_M)
            else:
                self.skipped_samples += 1
        track = self.path.track(est.p, est.eta)
        est.eta = track[0]
        t1 = _time.perf_counter()
        truth = s.truth
        if self.control_on_truth:
            if truth is None:
                raise ValueError(f"framework {self.framework.name} controls on the true state: the source gives none")
            R = truth[3] if truth[3] is not None else matrix_from_quat(truth[2])
            cmd = self.controller.command(truth[0], truth[1], R, self.dt)
        else:
            cmd = self.controller.command(est.p, est.v, est.R, self.dt, track=track)
        t2 = _time.perf_counter()
        log.add_imu(s.imu_time, s.accel, s.gyro)
        for b in s.baro:
            log.add_baro(b[0], b[1])
        for r in s.ranges:
            log.add_range(r[0], r[1], r[2], r[3], r[4] if len(r) > 4 else TWR)
        log.add_estimate(s.time, est.p, est.v, est.R, cmd.eta)
        if truth is not None:
            log.add_truth(truth[0], truth[1], truth[2])
        timing = self.timing
        timing["estimator"] += t1 - t0
        timing["controller"] += t2 - t1
        timing["logger"] += _time.perf_counter() - t2
        self._eta_prev, self._eta_unwrapped, self.laps_completed, finished = lap_step(
            self._eta_prev, self._eta_unwrapped, self.laps_completed, cmd.eta, self.path.length)
        return cmd, finished

    def _zero_barometer(self, altitude: float) -> None:
        """Collect a zeroing reading; after the last one, the onboard o_bar = mean − initial height."""
        self._baro_zero_readings.append(altitude)
        self._baro_zero_left -= 1
        if not self._baro_zero_left:
            self.estimator.baro_offset = math.fsum(self._baro_zero_readings) / len(self._baro_zero_readings) \
                - self._baro_zero_height
            self._baro_offset_var = self.estimator.config.baro_std ** 2 / len(self._baro_zero_readings)
            self._baro_offset_set_at = self._now
            logger.info("barometer zeroed: offset %.3f m from %d readings", self.estimator.baro_offset,
                        len(self._baro_zero_readings))

    # ------------------------------------------------------------------ compiled periods
    @property
    def zeroing_barometer(self) -> bool:
        """Whether the barometer is still being zeroed (``baro_zero_samples`` readings to come)."""
        return bool(self._baro_zero_left)

    def compiled_arrays(self, command, steps: int, lap_start: float) -> RunnerArrays:
        """The runner as ``runner_period`` takes it (``RunnerArrays``), after ``steps`` periods of
        a lap started at lap_start s, its last command the ControlCommand ``command``: copies
        (``load_compiled_arrays`` takes them back)."""
        far = self._far
        ring = np.zeros(INNOVATION_WINDOW, dtype=np.int8)
        ring[:len(far)] = list(far)
        cmd = np.empty(10)
        cmd[0] = command.thrust
        cmd[1:4] = command.body_rate
        return RunnerArrays(np.array([self._eta_prev, self._eta_unwrapped, self.dt, lap_start, self.lap_timeout_s]),
                            np.array([self.laps_completed, self.skipped_samples, self._n_anchors,
                                      int(self.control_on_truth), steps, len(far), len(far) % INNOVATION_WINDOW],
                                     dtype=np.int64),
                            ring, self._last_imu[0].copy(), self._last_imu[1].copy(), cmd, self.path.half_window(0.5),
                            np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty((3, 3)), np.empty(7),
                            np.empty(7))

    def load_compiled_arrays(self, arrays: RunnerArrays, flown: int, t: float) -> None:
        """Take back the state of ``compiled_arrays`` after ``flown`` compiled periods, the last
        ending at t s."""
        f, i = arrays.f, arrays.i
        self._eta_prev, self._eta_unwrapped = float(f[0]), float(f[1])
        self.laps_completed, self.skipped_samples = int(i[0]), int(i[1])
        self._last_imu = (arrays.last_acc, arrays.last_gyr)
        if flown:
            self._now = t
            n_far, head = int(i[5]), int(i[6])
            ring = arrays.far_ring
            self._far.clear()
            self._far.extend((ring[:n_far] if n_far < INNOVATION_WINDOW else np.roll(ring, -head)).astype(bool).tolist())

    # ------------------------------------------------------------------ θ
    def own_baro_offset_std(self) -> float:
        """How well the vehicle's barometer offset holds now, m: the std it had when it was set
        (zeroing: σ_bar/√N; a server's: its ``baro_offset_std``) grown by the drift as a random
        walk, √(σ₀² + baro_drift²·(t − t_set)); inf while the vehicle has none of its own."""
        drift = getattr(self.estimator.config, "baro_drift", 0.0)
        return math.sqrt(self._baro_offset_var + drift * drift * max(0.0, self._now - self._baro_offset_set_at))

    def apply_update(self, body) -> bool:
        """Apply a bias_update (or welcome) body with θ: the framework's profiles and the barometer
        offset. Returns False (nothing applied) for None, a body whose status is not updated, or
        one whose θ does not fit this vehicle (another anchor count or n_basis, an unknown or
        invalid parametrization: logged, counted in ``theta_refused``; the lap is then degraded).

        The server's barometer offset is applied only when it is better supported than the
        vehicle's own: when the update carries no ``baro_offset_std`` (a server that does not
        say), or when that std is below ``own_baro_offset_std()``. A vehicle that zeroed its
        barometer (σ_bar/√N, e.g. 4 cm from 10 readings of 0.13 m) keeps its offset until its
        drift makes it less certain than the server's MAP estimate; one that did not (the
        thesis's) has none of its own and always applies the server's."""
        if body is None or body.get("status") != "updated":
            return False
        try:
            profiles = profiles_from_update(body, self.path.length, self.framework.applies)
            shape = (self._n_anchors, profiles.parametrization.n_basis)
            if profiles.theta_mean.shape != shape or profiles.theta_var.shape != shape:
                raise ValueError(f"θ of shape {profiles.theta_mean.shape}/{profiles.theta_var.shape}, "
                                 f"this vehicle needs {shape} ({self._n_anchors} anchors × n_basis)")
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            # a well-formed message whose θ does not fit this vehicle: fly on with the θ it has
            self.theta_refused += 1
            logger.warning("runner: θ of lap %s not applied, it does not fit this vehicle: %s",
                           body.get("iteration"), exc)
            return False
        self.estimator.bias = profiles
        server_std = body.get("baro_offset_std")
        if server_std is None or not math.isfinite(server_std):
            self.estimator.baro_offset = float(body["baro_offset"])
        elif server_std < self.own_baro_offset_std():
            self.estimator.baro_offset = float(body["baro_offset"])
            self._baro_offset_var = float(server_std) ** 2
            self._baro_offset_set_at = self._now
        else:
            self.baro_offsets_refused += 1
            logger.debug("kept the onboard barometer offset (std %.3f m) over the server's (%.3f m)",
                         self.own_baro_offset_std(), server_std)
        self.theta_iteration = int(body["iteration"])
        return True

    def _take_update(self, body) -> bool:
        """A bias_update from the link: applied, and recorded (``writer``) if it was."""
        applied = self.apply_update(body)
        if applied and self.writer is not None:
            self.writer.update(body)
        return applied

    # ------------------------------------------------------------------ the flight
    def run(self, source, laps: int, on_lap=None, on_lap_log=None) -> RunResult:
        """Fly ``laps`` laps (or until the source ends) and return the RunResult.

        on_lap_log(row, log): called at each lap's end with the row ({iteration, duration_s,
        n_range}) and the lap's log (dict of arrays), before the link; whatever it adds to the
        row goes into the result (the wiring adds the evaluation against truth there).
        on_lap(row): called once the lap's row is complete (progress)."""
        result = RunResult()
        link = self.link
        if link is not None and not self.realtime:
            # a refusal (busy, a framework the server does not run, bad tuning) is said once and
            # the vehicle flies on without θ, saying hello again at each lap's end: it never
            # loses the flight (its laps are marked degraded)
            try:
                welcome = link.connect()
            except ConnectionRefusedError as exc:
                logger.warning("%s; flying on without θ (hello again at each lap's end)", exc)
                welcome = None
            if welcome is not None and "theta_mean" in welcome:
                if self.writer is not None:
                    self.writer.welcome(welcome)
                self.apply_update({**welcome, "status": "updated"})
        elif link is not None:
            link.start()  # never wait for the network in realtime
        if self.realtime:
            # real-time hygiene: everything alive now (modules, the scenario, the server's test
            # scaffolding...) moves to the collector's permanent generation, so a full collection
            # during the flight traverses only the flight's own objects, not the tens-of-ms pause
            # of a full collection in a 5 ms period
            gc.freeze()
        try:
            return self._run(source, laps, on_lap, on_lap_log, result)
        except FlightDiverged as exc:
            exc.iterations = list(result.iterations)
            raise
        finally:
            if self.realtime:
                gc.unfreeze()

    def _run(self, source, laps, on_lap, on_lap_log, result) -> RunResult:
        link = self.link
        wall0 = _time.perf_counter()
        cmd = None
        lap_start = t_first = None
        steps = 0
        sent_at = {}
        worst_step = lap_worst = 0.0
        last_wall = wall0
        t = 0.0
        rows = result.iterations
        advance = None if self.realtime else getattr(source, "advance", None)
        while len(rows) < laps:
            if advance is not None and cmd is not None:
                t_src = _time.perf_counter()
                block = advance(self, cmd, steps, lap_start)
                if block is not None:
                    self.timing["compiled"] = self.timing.get("compiled", 0.0) + _time.perf_counter() - t_src
                if block is not None and block[0]:  # none flown (the source's end): next_step says so
                    k, t, cmd, finished, truth = block
                    steps += k
                    if steps % DIVERGENCE_CHECK_STEPS == 0:
                        self._check_sane(len(rows) + 1, t, truth)
                    if finished or t - lap_start > self.lap_timeout_s:
                        self._end_lap(rows, t - lap_start, finished, on_lap_log, on_lap, sent_at, lap_worst)
                        lap_start = t
                    continue
            if self.realtime:
                got = link.poll()
                if got is not None:
                    self._realtime_reply(got, rows, sent_at)
            t_src = _time.perf_counter()
            s = source.next_step(cmd)
            now = _time.perf_counter()
            self.timing["source"] += now - t_src
            if self.realtime:  # the interval between consecutive periods' samples (a paced source sleeps before)
                lap_worst = max(lap_worst, now - last_wall)
                last_wall = now
            if s is None:  # the source has ended: a partial lap is kept, marked not completed
                if len(self.logger):
                    self._end_lap(rows, t - lap_start, False, on_lap_log, on_lap, sent_at, lap_worst)
                break
            t = s.time
            if lap_start is None:
                lap_start = t_first = t - (self.dt if s.dt is None else s.dt)
            cmd, finished = self.step(s)
            steps += 1
            if steps % DIVERGENCE_CHECK_STEPS == 0:
                self._check_sane(len(rows) + 1, t, s.truth)
            timed_out = t - lap_start > self.lap_timeout_s
            if finished or timed_out:
                worst_step = max(worst_step, lap_worst)
                self._end_lap(rows, t - lap_start, finished, on_lap_log, on_lap, sent_at, lap_worst)
                lap_worst = 0.0
                lap_start = t
        result.sim_time_s = 0.0 if t_first is None else t - t_first
        result.wall_time_s = _time.perf_counter() - wall0
        result.bias = self.estimator.bias
        result.timing = dict(self.timing)
        if self.realtime:
            result.timing["worst_step_interval"] = max(worst_step, lap_worst)
        return result

    def _end_lap(self, rows, duration, completed, on_lap_log, on_lap, sent_at, lap_worst):
        log = self.logger.finish()
        est = self.estimator
        j = len(rows) + 1
        row = {"iteration": j, "duration_s": round(duration, 6), "n_range": int(log["range"].size)}
        if on_lap_log is not None:
            on_lap_log(row, log)
        if not completed:
            row["completed"] = False
        if self.skipped_samples > self._skipped_before:
            row["skipped_samples"] = self.skipped_samples - self._skipped_before
            logger.warning("lap %d: %d non-finite or unusable sensor samples skipped", j, row["skipped_samples"])
            self._skipped_before = self.skipped_samples
        rows.append(row)
        body = {"iteration": j, "baro_offset": float(est.baro_offset), **log}
        if self.writer is not None:
            self.writer.lap(body)
        link = self.link
        if link is not None and self.realtime:
            # a lap is degraded if it was flown without the θ of the lap before it
            row["theta_from_lap"] = self.theta_iteration
            row["worst_step_interval_s"] = round(lap_worst, 6)
            if j > 1 and self.theta_iteration < j - 1:
                row["degraded"] = True
            sent_at[j] = _time.perf_counter()
            link.end_of_lap(j, log, est.baro_offset)
        elif link is not None:
            t0 = _time.perf_counter()
            reply = link.end_of_lap(j, log, est.baro_offset)
            row["offboard_latency_s"] = round(_time.perf_counter() - t0, 6)
            if not self._take_update(reply):
                row["degraded"] = True
            if reply is not None:
                row["offboard"] = offboard_summary(reply)
        if on_lap is not None:
            on_lap(row)

    def _realtime_reply(self, body, rows, sent_at):
        j = int(body["iteration"])
        if 1 <= j <= len(rows):
            now = _time.perf_counter()
            rows[j - 1]["offboard_latency_s"] = round(now - sent_at.get(j, now), 6)
            rows[j - 1]["offboard"] = offboard_summary(body)
        self._take_update(body)

    def _check_sane(self, lap: int, t: float, truth) -> None:
        """FlightDiverged if the estimate is non-finite or out of the arena, the truth (where there
        is one) out of the arena, the estimate more than MAX_PATH_DEVIATION_M from the path, or
        INNOVATION_FAR_SHARE of the last INNOVATION_WINDOW ranges disagree with it by more than
        INNOVATION_LIMIT_M (the vehicle is lost although every number is finite)."""
        p = self.estimator.p
        far = self._far
        code, off_path, n_far = sanity_code(
            np.asarray(p, dtype=np.float64), _NO_TRUTH if truth is None else np.asarray(truth[0], dtype=np.float64),
            truth is not None, float(self.estimator.eta), np.array(far, dtype=np.int8), len(far),
            self.path.compiled_tables())
        if code == SANE:
            return
        why = ""
        if code == OFF_PATH:
            why = f": the estimate is {off_path:.1f} m from the path"
        elif code == RANGES_DISAGREE:
            why = (f": {n_far} of the last {far.maxlen} ranges disagree with the estimate by more than "
                   f"{INNOVATION_LIMIT_M:g} m")
        where = f", true position {np.round(truth[0], 2).tolist()}" if truth is not None else ""
        raise FlightDiverged(f"lap {lap} at t = {t:.2f} s{why}{where}, estimate {np.round(p, 2).tolist()}")


_NO_TRUTH = np.zeros(3)
