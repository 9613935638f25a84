"""The ``uwb-ibe`` command line (click): the group ``main`` and every command, one module per
command group (docs/architecture.md, "The command line").

The CLI is where the simulator (``sim``) and the vehicle's flight stack (``onboard``) are wired
together; neither imports the other. Its modules parse and check the arguments, call one
function of the library (``uwb_ibe``'s other modules, ``onboard``, ``offboard``, ``protocol``)
and print what it returns; importing this package registers every command on ``main``.
"""
from __future__ import annotations

import logging
import sys

import click

__all__ = ["main", "COMMANDS"]


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="uwb-ibe")
@click.option("-v", "--verbose", count=True, help="More log messages on stderr (-v: debug).")
@click.option("-q", "--quiet", "quiet_logs", is_flag=True, help="Only warnings and errors on stderr.")
def main(verbose, quiet_logs):
    """uwb-ibe: iterative bias estimation for a UWB-localized quadcopter.

    A simulated quadcopter flies a closed path lap after lap under its onboard estimator and
    path-following controller; ranges to UWB anchors are biased where obstacles block the line of
    sight. See the README for the frameworks and the quick start.
    """
    from uwb_ibe.api import single_threaded_blas

    single_threaded_blas()
    level = logging.WARNING if quiet_logs else (logging.DEBUG if verbose else logging.INFO)
    _configure_logging(level)


class _Format(logging.Formatter):
    """The message alone at info, with the level name in front of it otherwise."""

    def format(self, record):
        text = record.getMessage()
        return text if record.levelno == logging.INFO else f"{record.levelname.lower()}: {text}"


class _Stderr(logging.StreamHandler):
    """A handler that writes to whatever sys.stderr is now (click's test runner swaps it)."""

    def emit(self, record):
        self.stream = sys.stderr
        super().emit(record)


def _configure_logging(level: int) -> None:
    """Log records of our packages to stderr, one line each (message only at info, with the level
    name above it); third-party libraries log at warning and above."""
    handler = _Stderr()
    handler.setFormatter(_Format())
    root = logging.getLogger()
    for old in list(root.handlers):
        if isinstance(old, _Stderr):
            root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(logging.WARNING)
    for name in ("uwb_ibe", "uwb_ibe.protocol", "uwb_ibe.onboard", "uwb_ibe.offboard", "uwb_ibe.sim"):
        logging.getLogger(name).setLevel(level)


from uwb_ibe.cli import analyse, calibrate, compare, demo, importing, keys, offboard, onboard, tune  # noqa: E402

#: the top-level commands and groups
COMMANDS = (onboard.onboard, offboard.offboard, keys.keys, demo.demo, compare.compare, compare.results,
            calibrate.calibrate, analyse.analyse, tune.tune, importing.import_group)

for _command in COMMANDS:
    main.add_command(_command)
del _command
