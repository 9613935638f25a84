"""``uwb-ibe analyse observability``: the local observability of lap MAPs on a set-up, from one
simulated lap of ``base`` to the written report (the analysis itself is ``uwb_ibe.observability``)."""
from __future__ import annotations

import sys

__all__ = ["AnalysisError", "observability_report"]


class AnalysisError(ValueError):
    """A θ spread check or a candidate ranking that cannot be run as asked; the message says why."""


def _say(text: str, err: bool = False) -> None:
    print(text, file=sys.stderr if err else sys.stdout, flush=True)


def observability_report(scenario, frameworks, seed: int, lap: int, layouts=None, validate_seeds: int = 0,
                         out="observability-out", command: str = "uwb-ibe analyse observability",
                         say=_say) -> list:
    """Fly lap ``lap`` of ``base`` on ``scenario`` (seed ``seed``), analyse each of ``frameworks``
    (names in ``uwb_ibe.observability.FRAMEWORKS``) on it and write the report into ``out``
    (``write_report``, headed by ``command``); returns the files written.

    layouts: candidate layouts (``read_candidates``) to rank with the first framework, or None;
    validate_seeds: the seeds of the θ spread check after one lap (0: none; an SBE has none).
    say(text, err): progress (err True) and one result line per framework (err False).
    AnalysisError where the spread check or the ranking refuses its input.
    """
    from uwb_ibe.flight import fly
    from uwb_ibe.observability import analyse, lap_model, rank_candidates, validate_theta_spread, write_report

    say(f"flying lap {lap} of base on {scenario.name} (seed {seed})", True)
    lap_log = fly(scenario, "base", lap, seed, keep_logs=True).logs[lap - 1]
    results, ranked, validation = {}, None, {}
    for fw in frameworks:
        say(f"{fw}: Fisher information at the truth, and the MAP's optimum", True)
        r = analyse(lap_model(scenario, fw, log=lap_log))
        results[(scenario.name, fw)] = r
        say(f"  {fw}: shift std x {r['shift_std'][0]:.3f} y {r['shift_std'][1]:.3f} z {r['shift_std'][2]:.3f} m; "
            f"optimum {r['optimum']['position_error_median']:.3f} m from the truth (median), the onboard "
            f"estimate {r['onboard_position_error_median']:.3f} m", False)
        if validate_seeds and fw.startswith("sbe"):
            say(f"{fw}: no θ spread check (it runs the server's lap update; an SBE learns onboard)", True)
        elif validate_seeds:
            say(f"{fw}: θ after one lap over {validate_seeds} seeds", True)
            try:
                validation[(scenario.name, fw)] = validate_theta_spread(scenario, fw, validate_seeds, lap)
            except ValueError as exc:
                raise AnalysisError(str(exc)) from None
    if layouts:
        say(f"ranking {len(layouts)} candidate layouts ({frameworks[0]})", True)
        try:
            ranked = rank_candidates(scenario, frameworks[0], layouts, log=lap_log)
        except ValueError as exc:
            raise AnalysisError(str(exc)) from None
    return write_report(results, out, ranked, validation or None, command)
