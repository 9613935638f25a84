"""The vehicle's side of the framework registry: which estimator each framework flies.

``ONBOARD_ESTIMATORS`` maps every framework that runs onboard (``uwb_ibe.protocol.frameworks``,
``runs == "onboard"``) to a factory; every framework that learns offboard flies the online
estimator of section 3-1 with the θ the server sends (``OFFBOARD_ESTIMATOR``). A test checks
that the map covers the registry's onboard frameworks exactly. Factories take
``(path, anchor_positions, config, position, **options)``: ``path`` a uwb_ibe.protocol.path.ReferencePath,
``anchor_positions`` (A, 3) m, ``config`` an EstimatorConfig, ``position`` (3,) m the initial
estimate; ``options`` go to the estimator's constructor (e.g. the SBE's tuning).
"""
from __future__ import annotations

from functools import partial

from uwb_ibe.onboard.estimator import EstimatorConfig, OnlineEstimator
from uwb_ibe.onboard.robust import make_robust
from uwb_ibe.onboard.sbe import make_sbe
from uwb_ibe.protocol.frameworks import ONBOARD, get_framework

__all__ = ["ONBOARD_ESTIMATORS", "OFFBOARD_ESTIMATOR", "make_estimator"]


def _online(path, anchor_positions, config=None, position=None, **options) -> OnlineEstimator:
    return OnlineEstimator(path, anchor_positions, config, position=position, **options)


#: framework name → estimator factory, for the frameworks that run onboard
ONBOARD_ESTIMATORS = {
    "truth": _online,     # the estimator runs; the controller is fed the true state instead
    "base": _online,
    "oracle": _online,    # given the true profile as its θ by whoever knows it (the simulator)
    "sbe": partial(make_sbe, "sbe"),
    "sbe-3": partial(make_sbe, "sbe-3"),
    "sbe-const": partial(make_sbe, "sbe-const"),
    "sbe-const-md": partial(make_sbe, "sbe-const-md"),
    "robust": make_robust,
}

#: the estimator of every framework that learns offboard
OFFBOARD_ESTIMATOR = _online


def make_estimator(framework: str, path, anchor_positions, config: EstimatorConfig | None = None,
                   position=None, **options):
    """The estimator a vehicle flying ``framework`` runs (see the module doc); ValueError for a
    framework the registry does not know."""
    entry = get_framework(framework)
    factory = ONBOARD_ESTIMATORS[entry.name] if entry.runs == ONBOARD else OFFBOARD_ESTIMATOR
    return factory(path, anchor_positions, config, position, **options)
