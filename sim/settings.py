"""The simulator's settings: a scenario's sensor, realistic-error and vehicle tables.

Each table is a frozen dataclass whose keys are declared once (``uwb_ibe.protocol.spec.setting``: unit,
default, bounds, doc line) and checked however it is built — by a scenario file
(``uwb_ibe.sim.scenario.parse_scenario``, which puts the table's name in front of the message),
``dataclasses.replace`` or a direct call. The simulated noise is what the world adds; it may be 0.
The noise the vehicle's estimator assumes is another setting (``uwb_ibe.onboard.estimator.EstimatorConfig``),
with its own floor; ``uwb_ibe.sim.scenario`` checks that a scenario file's noise is one the estimator
can assume, since the simulator's vehicle assumes it.

Units are SI: metres, seconds, hertz, radians. Sim/README.md documents every key.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from uwb_ibe.protocol.limits import MAX_BARO_OFFSET_M, MAX_RANGE_BIAS_M
from uwb_ibe.protocol.spec import SettingError, check, setting, show

__all__ = ["CONTROL_RATE_HZ", "MAX_IMU_RATE_HZ", "UWB_MODES", "UwbErrorConfig", "ImuErrorConfig", "SensorConfig",
           "VehicleConfig", "readonly"]

CONTROL_RATE_HZ = 200.0
MAX_IMU_RATE_HZ = 8000.0
#: the ``sensors.uwb_mode`` values: two-way ranges to one anchor at a time (round robin), or TDOA
#: range differences of consecutive anchors in a fixed schedule (TDoA2) or of random pairs (TDoA3)
UWB_MODES = ("twr", "tdoa2", "tdoa3")


def readonly(x, shape_tail: tuple[int, ...] | None = None) -> np.ndarray:
    """A read-only float64 copy of ``x`` (reshaped to (-1, *shape_tail) where given)."""
    a = np.array(x, dtype=np.float64)
    if shape_tail is not None and a.shape[a.ndim - len(shape_tail):] != shape_tail:
        a = a.reshape((-1,) + shape_tail)
    a.setflags(write=False)
    return a


def _probability(default, doc, **bounds):
    return setting(default, "1", doc, low=0.0, high=1.0, **bounds)


@dataclass(frozen=True)
class UwbErrorConfig:
    """The realistic UWB error model (all off by default; sim/README.md "Realistic errors")."""

    offset_range: tuple | None = setting(
        None, "m", "per-anchor constant offsets drawn uniformly in [lo, hi] once per seed, added to each anchor's "
        "`antenna_offset` (none: only `antenna_offset`)", shape="range")
    los_excess_mean: float = setting(
        0.0, "m", "mean of an exponential excess added to every range (LOS noise becomes ex-Gaussian: skewed, "
        "mean shifted by this value)", low=0.0, high=MAX_RANGE_BIAS_M)
    nlos_correlation_length: float = setting(
        0.5, "m", "correlation length, in metres travelled by the tag, of the non-repeatable NLOS error "
        "(an Ornstein–Uhlenbeck process per anchor; re-drawn on every pass when ≪ the lap length)",
        low=0.0, low_open=True, high=1e4)
    outlier_rate: float = _probability(0.0, "probability that a range is a gross outlier")
    outlier_scale: float = setting(0.5, "m", "mean size of an outlier (exponential)", low=0.0, high=MAX_RANGE_BIAS_M)
    outlier_negative_share: float = _probability(0.0, "share of outliers that are negative")
    orientation_amplitude: float = setting(
        0.0, "m", "tag-antenna orientation bias amplitude: bias = amplitude · (u · d), d the unit direction to the "
        "anchor in the body frame", low=0.0, high=MAX_RANGE_BIAS_M)
    orientation_axis: tuple = setting(
        (1.0, 0.0, 0.0), "—", "u, the body-frame direction of the largest orientation bias (normalised; not zero)",
        shape="vec3")
    drop_probability: float = _probability(
        0.0, "long-run share of ranges lost (packet loss); 1 is rejected (no range would ever arrive)",
        high_open=True)
    drop_burst_length: float = setting(
        1.0, "ranges", "mean length of a loss burst (Gilbert–Elliott two-state loss; 1: independent losses)", low=1.0, high=1e6)

    def __post_init__(self) -> None:
        check(self)


@dataclass(frozen=True)
class ImuErrorConfig:
    """The realistic IMU error model (all off by default): densities (None: the per-sample std of
    ``SensorConfig`` is given directly), turn-on bias stds, bias random walks and a low-pass
    cut-off (0: none)."""

    accel_noise_density: float | None = setting(
        None, "m/s²/√Hz", "accelerometer white-noise density; the per-sample std is density·√imu_rate (replaces "
        "`sensors.accel_noise`, which must then not be given)", low=0.0, high=100.0)
    gyro_noise_density: float | None = setting(
        None, "rad/s/√Hz", "gyroscope white-noise density (replaces `sensors.gyro_noise` likewise)", low=0.0, high=10.0)
    accel_bias_std: float = setting(0.0, "m/s²", "std of the accelerometer turn-on bias, drawn once per seed on each "
                                    "axis", low=0.0, high=100.0)
    gyro_bias_std: float = setting(0.0, "rad/s", "std of the gyroscope turn-on bias, drawn once per seed on each axis",
                                   low=0.0, high=10.0)
    accel_bias_walk: float = setting(0.0, "m/s²/√s", "random-walk intensity of the accelerometer bias (std grows as "
                                     "walk·√t)", low=0.0, high=100.0)
    gyro_bias_walk: float = setting(0.0, "rad/s/√s", "random-walk intensity of the gyroscope bias", low=0.0, high=10.0)
    lowpass_cutoff: float = setting(0.0, "Hz", "cut-off of a first-order low-pass on both IMU outputs (0: none; below "
                                    "imu_rate / 2)", low=0.0)

    def __post_init__(self) -> None:
        check(self)


def _rate(default, doc, high=None):
    return setting(default, "Hz", doc, low=0.0, low_open=True, high=high)


@dataclass(frozen=True)
class SensorConfig:
    """Sensor rates and noise levels (thesis appendix C defaults): the IMU a whole multiple of
    the 200 Hz control rate up to 8 kHz, at most one range and one barometer sample per control
    step. ``uwb``, ``imu``: the realistic models (off by default); with a density given,
    accel_noise / gyro_noise hold the per-sample std it implies."""

    imu_rate: float = _rate(1000.0, "IMU sample rate")
    accel_noise: float = setting(3.4, "m/s^2", "accelerometer white-noise std per sample (each axis)", low=0.0, high=1000.0)
    gyro_noise: float = setting(0.14, "rad/s", "gyroscope white-noise std per sample (each axis)", low=0.0, high=100.0)
    baro_rate: float = _rate(50.0, "barometer sample rate", high=CONTROL_RATE_HZ)
    baro_noise: float = setting(0.44, "m", "barometer white-noise std", low=0.0, high=100.0)
    baro_drift: float = setting(0.01, "m/√s", "random-walk intensity of the barometer offset", low=0.0, high=10.0)
    baro_initial_offset: float = setting(0.3, "m", "barometer offset at t = 0", low=-MAX_BARO_OFFSET_M,
                                         high=MAX_BARO_OFFSET_M)
    uwb_rate: float = _rate(200.0, "UWB measurement rate (one range, or one range difference with TDOA, per "
                            "measurement)", high=CONTROL_RATE_HZ)
    uwb_noise: float = setting(0.05, "m", "UWB range noise std in line of sight (the Gaussian part)", low=0.0, high=MAX_RANGE_BIAS_M)
    uwb_mode: str = setting("twr", "-", "how the tag ranges: `twr` two-way ranges, one anchor per measurement in "
                            "round robin; `tdoa2` range differences of consecutive anchors (k + 1, k) in a fixed "
                            "schedule; `tdoa3` range differences of a random ordered pair", shape="choice",
                            choices=UWB_MODES)
    uwb: UwbErrorConfig = field(default_factory=UwbErrorConfig)
    imu: ImuErrorConfig = field(default_factory=ImuErrorConfig)

    def __post_init__(self) -> None:
        check(self)
        if not (isinstance(self.uwb_mode, str) and self.uwb_mode in UWB_MODES):
            raise SettingError("uwb_mode", f"must be one of {', '.join(repr(m) for m in UWB_MODES)}, "
                               f"got {show(self.uwb_mode)}")
        multiple = self.imu_rate / CONTROL_RATE_HZ
        if not (CONTROL_RATE_HZ <= self.imu_rate <= MAX_IMU_RATE_HZ and abs(multiple - round(multiple)) < 1e-9):
            raise SettingError("imu_rate", f"must be a whole multiple of the {CONTROL_RATE_HZ:g} Hz control rate from "
                               f"{CONTROL_RATE_HZ:g} to {MAX_IMU_RATE_HZ:g} Hz (the simulator steps the IMU within "
                               f"each control step), got {self.imu_rate:g}")
        if not self.imu.lowpass_cutoff < 0.5 * self.imu_rate:
            raise SettingError("imu.lowpass_cutoff", f"must be below imu_rate / 2 = {0.5 * self.imu_rate:g} Hz, "
                               f"got {self.imu.lowpass_cutoff:g}")

    @property
    def tdoa(self) -> bool:
        """Whether the tag measures TDOA range differences (``uwb_mode`` tdoa2 or tdoa3)."""
        return self.uwb_mode != "twr"


@dataclass(frozen=True, eq=False)
class VehicleConfig:
    """Simulated vehicle settings. ``start_offset``: (3,) initial position relative to the path's
    first waypoint, m. ``anchor_offset_deviation`` and ``absolute_height`` are what the vehicle's
    profile declares in its hello (``offset_deviation_std``, ``baro_offset_prior_std``)."""

    rate_time_constant: float = setting(0.03, "s", "first-order lag of the inner body-rate loop", low=0.0,
                                        low_open=True, high=10.0)
    thrust_time_constant: float = setting(0.03, "s", "first-order lag of the collective thrust", low=0.0,
                                          low_open=True, high=10.0)
    drag: float = setting(0.1, "1/s", "linear drag coefficient", low=0.0, high=50.0)
    start_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    zero_barometer: bool = setting(False, "-", "the vehicle zeroes its barometer at the start (its onboard offset is "
                                   "the first readings minus its initial height) instead of starting from o_bar = 0")
    anchor_offset_deviation: float = setting(0.0, "m", "the scale of the anchors' offsets about their common delay "
                                             "that the vehicle's profile declares (0: none declared, free offsets)",
                                             low=0.0, high=MAX_RANGE_BIAS_M)
    absolute_height: bool = setting(False, "-", "the height sensor is an absolute one (offset known to be 0), "
                                    "declared in the hello")

    def __post_init__(self) -> None:
        check(self)
        object.__setattr__(self, "start_offset", readonly(self.start_offset).reshape(3))
        self.start_offset.setflags(write=False)

