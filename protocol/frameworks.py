"""The framework registry: the one place that says which frameworks exist and what each one is.

A *framework* is one way of flying the repeated path: with or without bias learning, learned
onboard or by the server. Both processes import this registry and map its names to their own
implementations — the vehicle to an estimator factory (``uwb_ibe.onboard.estimators``), the server to a
lap pipeline (``uwb_ibe.offboard.frameworks``) — and a test checks that those maps cover it exactly.
Every list of frameworks elsewhere (the CLI's choices and help texts, the protocol schema, the
tables in protocol/README.md and the READMEs) is derived from ``FRAMEWORKS``.

Facts per framework (``Framework``):

* ``runs`` — ``"onboard"``: everything happens on the vehicle, no server; ``"offboard"``: the
  server learns θ from the lap logs and pushes it back (the vehicle needs ``--server``).
* ``applies`` — which learned profiles the vehicle's estimator applies from a ``bias_update``:
  ``("mean", "variance")``, ``("variance",)`` (F-3) or ``("mean",)`` (F-4); empty for the
  frameworks that receive no θ.
* ``constant`` — the learned profile is one value per anchor, not a function of η (F-4).
* ``ground_truth`` — what ground truth the framework uses, if any: ``"state"`` (the controller is
  fed the true state, motion capture), ``"bias"`` (the true along-path bias profile) or
  ``"position"`` (the server computes range errors from the logged true position). Frameworks
  with ground truth are the thesis's bounds and best cases, not something a real vehicle without
  motion capture can fly.
* ``description`` — one line, used in help texts and the generated tables.
* ``thesis`` — where the thesis describes it.
* ``tdoa`` — whether it flies with TDOA range differences (``uwb_ibe.protocol.ranging``); a vehicle or
  server asked to run one that does not refuses it in one line.
* ``tuning`` — offboard frameworks: the dataclass of the ``hello.tuning`` keys the server takes
  for it (``uwb_ibe.protocol.tuning``); None for the onboard ones.

Adding a framework: one entry here, plus its implementation on the side where it runs (an
estimator factory in ``onboard/estimators.py`` or a pipeline in ``offboard/frameworks.py``);
``docs/architecture.md`` walks through it.
"""
from __future__ import annotations

from dataclasses import dataclass

from uwb_ibe.protocol.tuning import IbeTuning, RibeThesisTuning, RibeTuning, RlsTuning

__all__ = ["Framework", "FRAMEWORKS", "FRAMEWORK_NAMES", "ONBOARD", "OFFBOARD", "get_framework",
           "framework_names", "framework_table", "PROFILE_KINDS", "tdoa_refusal"]

ONBOARD = "onboard"
OFFBOARD = "offboard"
PROFILE_KINDS = ("mean", "variance")
_GROUND_TRUTH = (None, "state", "bias", "position")


@dataclass(frozen=True)
class Framework:
    """One registry entry (see the module doc for each field's meaning)."""

    name: str
    runs: str
    description: str
    applies: tuple = ()
    constant: bool = False
    ground_truth: str | None = None
    thesis: str = ""
    tuning: type | None = None
    tdoa: bool = False

    def __post_init__(self):
        if self.runs not in (ONBOARD, OFFBOARD):
            raise ValueError(f"framework {self.name}: runs must be {ONBOARD!r} or {OFFBOARD!r}, got {self.runs!r}")
        if not set(self.applies) <= set(PROFILE_KINDS):
            raise ValueError(f"framework {self.name}: applies must be a subset of {PROFILE_KINDS}, got {self.applies}")
        if self.runs == OFFBOARD and not self.applies:
            raise ValueError(f"framework {self.name}: an offboard framework must apply at least one profile")
        if (self.tuning is None) == (self.runs == OFFBOARD):
            raise ValueError(f"framework {self.name}: an offboard framework has a tuning class, an onboard one none")
        if self.ground_truth not in _GROUND_TRUTH:
            raise ValueError(f"framework {self.name}: ground_truth must be one of {_GROUND_TRUTH}, got {self.ground_truth!r}")

    @property
    def needs_server(self) -> bool:
        """True if θ is learned by the offboard server (the vehicle needs a link)."""
        return self.runs == OFFBOARD


_ALL = (
    Framework("truth", ONBOARD, "the controller is fed the true state (flying on motion capture)",
              ground_truth="state", thesis="appendix D", tdoa=True),
    Framework("base", ONBOARD, "no bias estimation: the online estimator alone", thesis="3-1", tdoa=True),
    Framework("oracle", ONBOARD, "the estimator is given the true along-path bias profile (an upper bound)",
              applies=("mean", "variance"), ground_truth="bias", tdoa=True),
    Framework("sbe", ONBOARD, "sequential bias estimation onboard, Fourier N_b = 11", thesis="chapter 4"),
    Framework("sbe-3", ONBOARD, "sequential bias estimation onboard, Fourier N_b = 3", thesis="chapter 4"),
    Framework("sbe-const", ONBOARD, "sequential bias estimation onboard, a constant bias per anchor (N_b = 1)",
              constant=True, thesis="F-4"),
    Framework("sbe-const-md", ONBOARD, "sbe-const with Mahalanobis gating of the ranges", constant=True,
              thesis="F-4"),
    Framework("robust", ONBOARD, "Geman-McClure M-estimation of the range update (common practice)", tdoa=True),
    Framework("mc", OFFBOARD, "the server learns θ from the true range errors (motion-capture best case)",
              applies=("mean", "variance"), ground_truth="position", thesis="5-2", tuning=RlsTuning, tdoa=True),
    Framework("ribe-thesis", OFFBOARD, "reliable iterative bias estimation as the thesis writes it: the plain "
              "classifier, the least-squares spline MAP, RLS", applies=("mean", "variance"),
              thesis="chapter 6, the paper", tuning=RibeThesisTuning),
    Framework("ribe", OFFBOARD, "ribe-thesis with this project's additions (temporal vote, refinement, Huber "
              "loss, learned offsets, ...)", applies=("mean", "variance"), thesis="chapter 6 + additions",
              tuning=RibeTuning, tdoa=True),
    Framework("ribe-var", OFFBOARD, "ribe, the vehicle applies only the variance profile",
              applies=("variance",), thesis="F-3", tuning=RibeTuning, tdoa=True),
    Framework("ribe-const", OFFBOARD, "ribe with a constant bias mean and variance per anchor",
              applies=("mean", "variance"), constant=True, thesis="F-4", tuning=RibeTuning, tdoa=True),
    Framework("ibe", OFFBOARD, "iterative bias estimation: spline MAP over all ranges with bias trajectories",
              applies=("mean", "variance"), thesis="chapter 5", tuning=IbeTuning),
)

#: name → Framework, in the order the CLI and the docs list them
FRAMEWORKS: dict[str, Framework] = {f.name: f for f in _ALL}
FRAMEWORK_NAMES: tuple = tuple(FRAMEWORKS)


def framework_names(runs: str | None = None) -> tuple:
    """Names of the frameworks, all or those that run ``"onboard"`` / ``"offboard"``."""
    return tuple(f.name for f in FRAMEWORKS.values() if runs is None or f.runs == runs)


def get_framework(name: str) -> Framework:
    """The registry entry of ``name``; ValueError naming the known ones otherwise."""
    try:
        return FRAMEWORKS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown framework {name!r} (known: {', '.join(FRAMEWORK_NAMES)})") from None


def tdoa_refusal(name: str) -> str | None:
    """The one line refusing framework ``name`` for TDOA range differences, or None if it flies them."""
    if get_framework(name).tdoa:
        return None
    able = ", ".join(f.name for f in FRAMEWORKS.values() if f.tdoa)
    return f"framework {name} does not support TDOA range differences (these do: {able})"


def framework_table() -> str:
    """The markdown table of the registry, as protocol/README.md and the README show it."""
    rows = ["| framework | runs | vehicle applies | ground truth | TDOA | what | thesis |", "|---|---|---|---|---|---|---|"]
    for f in FRAMEWORKS.values():
        applies = " + ".join(f.applies) + (" (constant)" if f.constant and f.applies else "") if f.applies else "-"
        rows.append(f"| `{f.name}` | {f.runs} | {applies} | {f.ground_truth or '-'} | {'yes' if f.tdoa else 'no'} | "
                    f"{f.description} | "
                    f"{f.thesis or '-'} |")
    return "\n".join(rows)
