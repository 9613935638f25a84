"""The simulator as a sensor source of the vehicle runner (``uwb_ibe.onboard.sources`` contract).

``SimulatorSource.next_step(command)`` drives the simulated plant (``uwb_ibe.sim.world.World``) with the
runner's last command for one control period and returns that period's sensor samples with the
simulator's truth. In ``realtime`` it first waits until the wall clock has caught up with the
simulated time, as a real vehicle's sensors would arrive.
"""
from __future__ import annotations

import time as _time

import numpy as np

from uwb_ibe.onboard.sources import SensorStep
from uwb_ibe.protocol.rotation import STANDARD_GRAVITY
from uwb_ibe.fast_loop import LAP_FINISHED, FastLoop

__all__ = ["SimulatorSource", "HOVER_THRUST"]

HOVER_THRUST = STANDARD_GRAVITY  # m/s², the mass-normalised thrust command before the controller's first one


class SimulatorSource:
    """World (uwb_ibe.sim.world.World) → SensorStep, one control period per call (see module doc).

    duration_s: None (unbounded: the runner stops after its laps) or the simulated time after
    which the source ends. truth_rotation: also give the true attitude as a matrix (for a runner
    that controls on the true state; it costs a few µs a period otherwise spent for nothing).
    """

    #: fly whole blocks of periods compiled (``uwb_ibe.fast_loop``) where they can be; False: every
    #: period through ``next_step`` and the runner's ``step`` (the reference the compiled loop is tested against)
    compiled = True

    def __init__(self, world, realtime: bool = False, duration_s: float | None = None, truth_rotation: bool = False):
        self.world = world
        self.truth_rotation = bool(truth_rotation)
        self.realtime = bool(realtime)
        self.duration_s = duration_s
        self._wall0 = None
        self._zero_rate = np.zeros(3)
        self._fast = None

    def advance(self, runner, command, steps: int, lap_start: float):
        """The runner's periods compiled (``uwb_ibe.onboard.runner``'s source contract, ``uwb_ibe.fast_loop``):
        None where they cannot be (``fast_loop.supported``), or in realtime."""
        if not self.compiled or self.realtime:
            return None
        if self._fast is None or self._fast.runner is not runner:
            self._fast = FastLoop(self.world, runner)
        if self._fast.static_reason:  # never for this flight: no per-period cost beyond this test
            return None
        block = self._fast.advance(command, steps, lap_start, self.duration_s)
        if block is None:
            return None
        steps, t, command, status, truth = block
        return steps, t, command, status == LAP_FINISHED, truth

    def next_step(self, command=None) -> SensorStep | None:
        world = self.world
        if self.duration_s is not None and world.time >= self.duration_s:
            return None
        if self.realtime:
            if self._wall0 is None:
                self._wall0 = _time.perf_counter() - world.time
            ahead = self._wall0 + world.time - _time.perf_counter()
            if ahead > 0:
                _time.sleep(ahead)
        if command is None:
            meas = world.step(HOVER_THRUST, self._zero_rate)
        else:
            meas = world.step(command.thrust, command.body_rate)
        r = meas.range
        vehicle = world.vehicle
        return SensorStep(world.time, meas.imu_time, meas.accel, meas.gyro,
                          [meas.baro] if meas.baro is not None else [],
                          [(r.time, r.anchor, r.range, r.los) + ((r.reference,) if r.reference >= 0 else ())]
                          if r is not None else [],
                          None, (*vehicle.position_velocity_attitude(), vehicle.R if self.truth_rotation else None))
