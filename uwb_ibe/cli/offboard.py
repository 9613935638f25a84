"""``uwb-ibe offboard``: the server process — serve vehicles, replay recorded laps through a pipeline."""
from __future__ import annotations

import logging
from pathlib import Path

import click

from uwb_ibe.protocol.frameworks import FRAMEWORKS
from uwb_ibe.cli.options import (FRAMEWORKS_OFFBOARD, Endpoint, FiniteFloatRange, OutputDir, frameworks_help,
                                 tuning_options, tuning_overrides)

__all__ = ["offboard", "offboard_serve", "offboard_replay"]


@click.group()
def offboard():
    """The server process: learns the bias profiles from the vehicles' lap logs."""


@offboard.command("serve")
@click.option("--bind", type=Endpoint(bind=True), default="tcp://127.0.0.1:5555", show_default=True,
              help="ZeroMQ endpoint to bind (ROUTER). Loopback by default; tcp://127.0.0.1:* picks a free port.")
@click.option("--max-message", type=click.IntRange(min=1024, max=1 << 30), default=16 * 1024 * 1024, show_default=True,
              help="Largest accepted frame, bytes; larger ones are answered with error too_large.")
@click.option("--state-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Keep the sessions in DIR/sessions.sqlite3, written after every update that learned "
                   "something (one transaction, before the reply) and resumed on restart. One server per "
                   "directory; a locked, unwritable or corrupt one stops the server at start with a message.")
@click.option("--curve-keys", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              help="Encrypt and authenticate with ZeroMQ CURVE: the server key pair and the accepted "
                   "vehicle public keys (DIR/authorized/*.key) from `uwb-ibe keys generate DIR`.")
@click.option("--max-sessions", type=click.IntRange(min=1), default=256, show_default=True,
              help="Most sessions held at once; when full, a new one replaces the longest-idle session "
                   "that never learned a lap and was idle for 2 minutes, else the hello is answered with "
                   "error busy.")
@click.option("--session-expiry", type=FiniteFloatRange(min=1.0), default=24 * 3600.0, show_default=True,
              help="Seconds a session may stay idle before the server forgets it (and its stored state).")
@click.option("--workers", type=click.IntRange(min=0, max=256), default=None,
              help="Worker processes solving laps, so that no lap blocks the server (0: solve in the socket "
                   "loop) [default: the cores].")
@click.option("--quiet", is_flag=True, help="Do not log each session event on stderr.")
def offboard_serve(bind, max_message, state_dir, curve_keys, max_sessions, session_expiry, workers, quiet):
    """Serve vehicles until interrupted (Ctrl-C or SIGTERM).

    Prints `listening on ENDPOINT` on stderr once bound, then one line per session event.
    """
    from uwb_ibe.protocol.transport import is_loopback_endpoint
    from uwb_ibe.serve import ServeError, serve_until_stopped, start_server

    if quiet:  # session events are info; warnings and errors still show
        logging.getLogger("uwb_ibe.offboard.server").setLevel(logging.WARNING)
    try:
        server, auth = start_server(bind, max_message=max_message, state_dir=state_dir, curve_keys=curve_keys,
                                    max_sessions=max_sessions, session_expiry_s=session_expiry, workers=workers)
    except ServeError as exc:
        raise click.ClickException(str(exc)) from None
    if not is_loopback_endpoint(server.endpoint) and curve_keys is None:
        click.echo(f"warning: {server.endpoint} is not a loopback address and the link is not encrypted: "
                   "any machine that reaches it can talk to this server (use --curve-keys)", err=True)
    try:
        serve_until_stopped(server, auth,
                            on_listening=lambda endpoint: click.echo(f"listening on {endpoint}", err=True))
    finally:
        click.echo(f"stopped ({server.counters['frames']} frames, {server.counters['updates']} updates, "
                   f"{server.counters['errors']} errors)", err=True)


@offboard.command("replay")
@click.argument("laps", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--framework", type=click.Choice(FRAMEWORKS_OFFBOARD), default="ribe", show_default=True,
              help="Pipeline to run: " + frameworks_help(FRAMEWORKS_OFFBOARD)
                   + ". Those with ground truth (" + ", ".join(n for n in FRAMEWORKS_OFFBOARD if FRAMEWORKS[n].ground_truth)
                   + ") need it in the logs.")
@click.option("--hello", "hello_file", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="The hello.msgpack with the geometry [default: hello.msgpack beside the first lap file].")
@click.option("--anchors", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Instead of --hello: a CSV of anchor positions x,y,z (m), one per row, in the logs' anchor order.")
@click.option("--waypoints", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="With --anchors: a CSV of the closed path's waypoints x,y,z (m).")
@click.option("--n-basis", type=click.IntRange(min=2), default=50, show_default=True,
              help="N_b of the piece-wise linear profiles (with --anchors).")
@click.option("--out", type=OutputDir(), default=Path("replay-out"), show_default=True,
              help="Directory for theta_j.npz, range_errors_j.npz, trajectory_j.npz and diagnostics.json.")
@tuning_options("A tuning key of the framework (protocol/README.md lists them), over the hello's; with "
                  "--anchors/--waypoints the only way to describe the vehicle (e.g. n_prior_samples, accel_std).")
def offboard_replay(laps, framework, hello_file, anchors, waypoints, n_basis, out, settings, tuning_file):
    """Run the server's pipeline over recorded lap logs (LAPS: lap_NNNN.msgpack files, in order).

    The lap-log format is one UWB-IBE/1 iteration_log message per file (protocol/README.md);
    `uwb-ibe onboard fly --save-logs DIR` writes it. Nothing here assumes the simulator: any
    rates, 4 to 16 anchors, ranges in any order, no ground truth.
    """
    from uwb_ibe.offboard.replay import hello_from_files, hello_with_tuning, replay
    from uwb_ibe.protocol.logfiles import read_message
    from uwb_ibe.protocol.messages import ProtocolError

    try:
        if anchors is not None or waypoints is not None:
            if anchors is None or waypoints is None:
                raise click.ClickException("--anchors and --waypoints go together")
            hello = hello_from_files(anchors, waypoints, framework, n_basis)
        else:
            hello_path = hello_file or laps[0].parent / "hello.msgpack"
            if not hello_path.exists():
                raise click.ClickException(f"no {hello_path}: give --hello FILE or --anchors/--waypoints CSV files")
            hello = read_message(hello_path, "hello")["body"]
        hello = hello_with_tuning(hello, framework, tuning_overrides(tuning_file, settings))

        def progress(s):
            d = s["diagnostics"]
            extra = (f"  reliable precision {d['reliable_precision']:.3f}" if "reliable_precision" in d else "")
            extra += (f"  MAP error median {d['map_position_error_median']:.3f} m" if "map_position_error_median" in d else "")
            click.echo(f"lap {s['iteration']:3d} {s['status']:8s} {s['timings'].get('total', 0.0):6.3f} s"
                       + (f"  ({s['reason']})" if s["reason"] else "") + extra, err=True)

        summaries = replay(hello, laps, out, framework=framework, progress=progress)
    except (ValueError, ProtocolError) as exc:  # TuningError among them
        raise click.ClickException(str(exc)) from None
    click.echo(f"wrote {out}: {len(summaries)} laps "
               f"({sum(s['status'] == 'updated' for s in summaries)} updated)")
