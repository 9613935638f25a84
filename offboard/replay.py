"""Offline replay of recorded laps: the server's pipeline over lap-log files (no socket).

On-disk lap logs (protocol/README.md, section 8; ``uwb_ibe.protocol.logfiles``): a directory with ``hello.msgpack`` (one encoded
``hello`` message: anchors, waypoints, parametrization, framework, tuning) and one file per lap,
``lap_0001.msgpack``, … each holding one encoded ``iteration_log`` message — the same bytes the
vehicle sends. ``uwb-ibe onboard fly --save-logs DIR`` writes them; a real vehicle's logger can
write them with ``uwb_ibe.protocol.logfiles.LapLogWriter``.

``replay(hello, lap_files, out_dir)`` runs one session over the laps in order and writes, per lap
j: ``theta_j.npz`` (θ mean/variance, barometer offset, status), ``range_errors_j.npz`` (time,
anchor, η, error, reliable), ``trajectory_j.npz`` (the MAP trajectory at the estimator times, for
the frameworks that have one), and ``diagnostics.json`` for all laps.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from uwb_ibe.offboard.session import Session
from uwb_ibe.protocol.frameworks import get_framework
from uwb_ibe.protocol.logfiles import read_message
from uwb_ibe.protocol.messages import make_message, validate
from uwb_ibe.protocol.tuning import keys_taken

__all__ = ["replay", "hello_from_files", "hello_with_tuning", "lap_order", "OUTPUTS"]


def hello_from_files(anchors_csv, waypoints_csv, framework: str, n_basis: int = 50,
                     parametrization: str = "piecewise_linear") -> dict:
    """A hello body from two CSV files of x, y, z rows (metres): anchors and path waypoints."""
    body = {"framework": framework, "parametrization": parametrization, "n_basis": int(n_basis)}
    for key, path in (("anchors", anchors_csv), ("waypoints", waypoints_csv)):
        try:
            arr = np.loadtxt(path, delimiter=",", ndmin=2, comments="#")
        except (OSError, ValueError) as exc:
            raise ValueError(f"{path}: cannot read {key} as CSV rows x, y, z: {exc}") from None
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise ValueError(f"{path}: {key} must have 3 columns (x, y, z), got shape {arr.shape}")
        body[key] = arr.astype(np.float64)
    return body


def hello_with_tuning(hello: dict, framework: str, overrides: dict) -> dict:
    """``hello`` with the tuning keys ``overrides`` over those of its tuning that ``framework``
    takes (``uwb_ibe.protocol.tuning.keys_taken``); ``hello`` itself where there are none. TuningError,
    its message ending in "(framework NAME)", for a key or value the framework's tuning class
    refuses."""
    if not overrides:
        return hello
    from uwb_ibe.protocol.tuning import TuningError, parse_tuning

    cls = get_framework(framework).tuning
    try:
        parse_tuning(cls, overrides)
    except TuningError as exc:
        raise TuningError(f"{exc} (framework {framework})") from None
    return {**hello, "tuning": {**keys_taken(cls, hello.get("tuning")), **overrides}}


#: what a replay writes into its output directory (an earlier replay's are replaced)
OUTPUTS = ("theta_*.npz", "range_errors_*.npz", "trajectory_*.npz", "diagnostics.json")


def lap_order(lap_files) -> list:
    """The lap files in lap order, every file read and validated first (so a bad file stops the
    replay before anything is written). ValueError naming the files if one is given twice or two
    hold the same lap index (e.g. the laps of two flights mixed) — a lap is never dropped or
    answered as a re-send silently."""
    seen: dict = {}
    for path in lap_files:
        path = Path(path)
        if path.resolve() in {p.resolve() for p in seen.values()}:
            raise ValueError(f"{path} is given twice")
        j = int(read_message(path, "iteration_log")["body"]["iteration"])
        if j in seen:
            raise ValueError(f"{seen[j]} and {path} both hold lap {j} (the laps of two flights?): replay one "
                             "flight's laps")
        seen[j] = path
    return [seen[j] for j in sorted(seen)]


def _write_json(path: Path, data) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=1, default=float) + "\n")
    tmp.replace(path)


def replay(hello: dict, lap_files, out_dir, framework: str | None = None, progress=None) -> list:
    """Run the pipeline over the laps (in lap order, ``lap_order``); returns the list of per-lap
    summaries. ``diagnostics.json`` is rewritten after every lap (a replay stopped half-way keeps
    the laps it did); an earlier replay's outputs in ``out_dir`` are replaced."""
    hello = dict(hello)
    if framework is not None and framework != hello.get("framework"):
        # the recorded tuning describes the vehicle (sensor noise, N_sub); keep the keys the
        # framework replayed takes and drop the others
        hello["tuning"] = keys_taken(get_framework(framework).tuning, hello.get("tuning"))
        hello["framework"] = framework
    validate(make_message("hello", "replay", 1, hello))  # ProtocolError naming the field: 3 anchors, NaN, N_b
    ordered = lap_order(lap_files)
    session = Session("replay", hello)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for pattern in OUTPUTS:
        for stale in out.glob(pattern):
            stale.unlink()
    summaries = []
    for path in ordered:
        msg = read_message(path, "iteration_log")
        body = msg["body"]
        update = session.process(body)
        j = int(body["iteration"])
        np.savez(out / f"theta_{j:04d}.npz", theta_mean=update["theta_mean"], theta_var=update["theta_var"],
                 baro_offset=update["baro_offset"], status=update["status"],
                 parametrization=update["parametrization"], n_basis=update["n_basis"])
        errors = session.last_errors
        if errors is not None:
            np.savez(out / f"range_errors_{j:04d}.npz", time=body["range_time"], anchor=errors.anchor,
                     eta=errors.eta, error=errors.error,
                     reliable=errors.reliable if errors.reliable is not None else np.ones(errors.error.size, bool),
                     **({"reference": errors.reference} if errors.reference is not None else {}))
            traj = errors.trajectory
            if traj is not None:
                t = body["est_time"]
                np.savez(out / f"trajectory_{j:04d}.npz", time=t, position=traj.position(t),
                         velocity=traj.velocity(t), quaternion=traj.quaternion(t),
                         antenna_offset=traj.antenna_offset, baro_offset=traj.baro_offset)  # the MAP's
                # (diagnostics.antenna_offset_a: what the session learned, uwb_ibe.offboard.lap_map.identified_offsets)
        summary = {"file": str(path), "iteration": j, "status": update["status"],
                   "reason": update.get("reason"), "diagnostics": update.get("diagnostics", {}),
                   "timings": update.get("timings", {}), "baro_offset": update["baro_offset"]}
        summaries.append(summary)
        _write_json(out / "diagnostics.json", summaries)
        if progress is not None:
            progress(summary)
    return summaries
