"""The vehicle's 200 Hz loop: estimator, controller, lap detection and the iteration log.

Sensor drivers (on a real vehicle) or the simulator (``sim``, wired in by the CLI) hand each
step's measurements to ``FlightStack.step``; it returns the command for the inner loop. The bias
profiles θ come from one place, ``FlightStack.bias`` (None: no bias), which later iterations'
updates replace between laps.
"""
from __future__ import annotations

import math
from time import perf_counter


from onboard.controller import ControllerConfig, PathFollowingController
from onboard.estimator import EstimatorConfig, OnlineEstimator
from onboard.logger import IterationLogger

__all__ = ["FlightStack"]


class FlightStack:
    """Online estimator + path-following controller + logger of one vehicle.

    path: protocol.path.ReferencePath; anchor_positions (A, 3) m; control_period s.
    A lap (iteration) ends when the controller's path variable η wraps past the lap length L
    (counted on the unwrapped η, so jitter around the start does not end a lap).
    """

    def __init__(self, path, anchor_positions, control_period: float,
                 estimator_config: EstimatorConfig | None = None,
                 controller_config: ControllerConfig | None = None,
                 initial_position=None):
        self.path = path
        self.dt = float(control_period)
        self.estimator = OnlineEstimator(path, anchor_positions, estimator_config, position=initial_position)
        self.controller = PathFollowingController(path, controller_config, eta=self.estimator.eta)
        self.logger = IterationLogger()
        self._eta_unwrapped = self.estimator.eta if self.estimator.eta < 0.5 * path.length else self.estimator.eta - path.length
        self._eta_prev = self.estimator.eta
        self.laps_completed = 0
        #: wall seconds spent in the estimator, the controller and the logger (benchmarks)
        self.timing = {"estimator": 0.0, "controller": 0.0, "logger": 0.0}

    @property
    def bias(self):
        """The bias profiles in use (protocol.bias.BiasProfiles) or None."""
        return self.estimator.bias

    @bias.setter
    def bias(self, profiles):
        self.estimator.bias = profiles

    def step(self, time, imu_time, accel, gyro, baro=None, range_meas=None, control_state=None):
        """One control period ending at ``time`` (s).

        imu_time (n,), accel (n, 3) m/s², gyro (n, 3) rad/s: the period's IMU samples.
        baro: (time, altitude m) or None. range_meas: (time, anchor, range m[, los]) or None.
        control_state: None to control on the estimate, or (p, v, R) to control on another state
        (the ``truth`` framework: flying on motion-capture data).
        Returns (ControlCommand, lap_finished: bool).
        """
        est = self.estimator
        log = self.logger
        t0 = perf_counter()
        est.predict(accel.mean(axis=0), gyro.mean(axis=0), self.dt)
        if baro is not None:
            est.update_baro(baro[1])
        if range_meas is not None:
            est.update_range(int(range_meas[1]), float(range_meas[2]))
        track = self.path.track(est.p, est.eta)
        est.eta = track[0]
        t1 = perf_counter()
        if control_state is None:
            cmd = self.controller.command(est.p, est.v, est.R, self.dt, track=track)
        else:
            cmd = self.controller.command(control_state[0], control_state[1], control_state[2], self.dt)
        t2 = perf_counter()
        log.add_imu(imu_time, accel, gyro)
        if baro is not None:
            log.add_baro(baro[0], baro[1])
        if range_meas is not None:
            log.add_range(range_meas[0], range_meas[1], range_meas[2], range_meas[3] if len(range_meas) > 3 else None)
        log.add_estimate(time, est.p, est.v, est.R, cmd.eta)
        timing = self.timing
        timing["estimator"] += t1 - t0
        timing["controller"] += t2 - t1
        timing["logger"] += perf_counter() - t2
        # lap detection on the unwrapped controller η
        L = self.path.length
        d = (cmd.eta - self._eta_prev + 0.5 * L) % L - 0.5 * L
        self._eta_prev = cmd.eta
        self._eta_unwrapped += d
        finished = math.floor(self._eta_unwrapped / L) > self.laps_completed
        if finished:
            self.laps_completed += 1
        return cmd, finished
