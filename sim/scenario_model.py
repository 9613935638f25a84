"""What a validated scenario is: the set-up a simulated flight is built from.

``Scenario``: the closed reference path (waypoints (N, 3) m, reference speed m/s), the anchors
(positions (A, 3) m, antenna offsets (A,) m), the ``Obstacles`` (B axis-aligned boxes and their
per-metre range bias and noise), the bias mode (one of ``BIAS_MODES``), the sensor and vehicle
settings (``uwb_ibe.sim.settings``) and the environment changes (``ObstacleChange``: an obstacle that
moves after a lap). All are frozen, their arrays float64 and read-only; the constructors check
shapes and the bias mode. Reading and validating a scenario file is ``uwb_ibe.sim.scenario``'s.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from uwb_ibe.sim.settings import SensorConfig, VehicleConfig, readonly

__all__ = ["BIAS_MODES", "ObstacleChange", "Obstacles", "Scenario"]

#: Allowed values of ``[bias] mode``: ray-cast through obstacles, truncated Fourier profile of the
#: true eta (N_b = 11), or piece-wise linear profile of the true eta (N_b = 100).
BIAS_MODES = ("field", "match", "mismatch")


_readonly = readonly


@dataclass(frozen=True, eq=False)
class ObstacleChange:
    """An environment change: obstacle index ``obstacle`` moves by ``move_by`` (3,) m once the
    vehicle has completed ``after_lap`` laps (counted on its true path variable)."""

    after_lap: int
    obstacle: int
    move_by: np.ndarray


_RANDOM_FIELDS = ("random_per_m", "random_skew", "random_tail")


@dataclass(frozen=True, eq=False)
class Obstacles:
    """B axis-aligned obstacle boxes (B may be 0).

    Attributes:
        names: B names.
        lower: (B, 3) minimum corners, m.
        upper: (B, 3) maximum corners, m (``upper > lower`` on every axis).
        bias_per_m: (B,) range bias per metre of anchor-tag segment inside the box, m/m.
        noise_per_m: (B,) extra range-noise std per metre inside the box, m/m.
        random_per_m: (B,) std of the non-repeatable NLOS error per metre inside the box, m/m
            (zeros when not given: the thesis's model).
        random_skew, random_tail: (B,) Tukey g and h of that error's shape (zeros: Gaussian;
            uwb_ibe.sim.sensor_errors.tukey_gh).
    """

    names: tuple[str, ...] = ()
    lower: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    upper: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    bias_per_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    noise_per_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    random_per_m: np.ndarray | None = None
    random_skew: np.ndarray | None = None
    random_tail: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "names", tuple(self.names))
        for name in _RANDOM_FIELDS:
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.zeros(len(self.names)))
        for name, tail in (("lower", (3,)), ("upper", (3,)), ("bias_per_m", None), ("noise_per_m", None),
                           *((f, None) for f in _RANDOM_FIELDS)):
            object.__setattr__(self, name, _readonly(getattr(self, name), tail))
        b = len(self.names)
        if not (self.lower.shape == self.upper.shape == (b, 3)
                and all(getattr(self, f).shape == (b,) for f in ("bias_per_m", "noise_per_m") + _RANDOM_FIELDS)):
            raise ValueError(
                f"Obstacles: inconsistent shapes: {b} names, lower {self.lower.shape}, upper {self.upper.shape}, "
                f"bias_per_m {self.bias_per_m.shape}, noise_per_m {self.noise_per_m.shape}"
            )

    def __len__(self) -> int:
        """Number of boxes B."""
        return len(self.names)


@dataclass(frozen=True, eq=False)
class Scenario:
    """A validated scenario.

    Attributes:
        name: scenario name (the file's ``name``).
        description: free text ("" when absent).
        source: where it was read from (a file path, or ``"<string>"``).
        waypoints: (N, 3) closed reference path waypoints, m, N >= 4 (the last joins the first).
        reference_speed: reference path speed d(eta)/dt, m/s.
        anchor_positions: (A, 3) anchor positions, m, A >= 4.
        antenna_offsets: (A,) constant range offset of each anchor's antenna, m.
        obstacles: the obstacle boxes.
        bias_mode: one of :data:`BIAS_MODES`.
        bias_noise: whether sensor noise is simulated (False: deterministic match/mismatch runs).
        sensors: sensor rates and noise levels.
        vehicle: vehicle settings.
        changes: environment changes (obstacles that move after a lap), in file order.
    """

    name: str
    description: str
    source: str
    waypoints: np.ndarray
    reference_speed: float
    anchor_positions: np.ndarray
    antenna_offsets: np.ndarray
    obstacles: Obstacles = field(default_factory=Obstacles)
    bias_mode: str = "field"
    bias_noise: bool = True
    sensors: SensorConfig = field(default_factory=SensorConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    changes: tuple = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "changes", tuple(self.changes))
        object.__setattr__(self, "waypoints", _readonly(self.waypoints, (3,)))
        object.__setattr__(self, "anchor_positions", _readonly(self.anchor_positions, (3,)))
        object.__setattr__(self, "antenna_offsets", _readonly(self.antenna_offsets).reshape(-1))
        self.antenna_offsets.setflags(write=False)
        if self.antenna_offsets.shape != (self.anchor_positions.shape[0],):
            raise ValueError(
                f"Scenario: antenna_offsets {self.antenna_offsets.shape} does not match "
                f"anchor_positions {self.anchor_positions.shape}"
            )
        if self.bias_mode not in BIAS_MODES:
            raise ValueError(f"Scenario: bias_mode must be one of {', '.join(BIAS_MODES)}, got {self.bias_mode!r}")

    @property
    def n_anchors(self) -> int:
        """Number of anchors A."""
        return int(self.anchor_positions.shape[0])
