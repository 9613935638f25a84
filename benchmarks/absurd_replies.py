"""Absurd replies benchmark: vehicles flown against a server that answers every lap with
``--per-lap`` schema-valid but absurd ``bias_update`` replies (each answering the lap: the right
``re``) before the real one.

The absurd replies, drawn at random per reply: a θ mean, θ variance, barometer offset or variance
floor far beyond physics (1e300, 1e6, one past the protocol's bound) or just within the bounds
(a 4.99 m bias on every anchor, a 24.9 m² variance, a 9,999 m barometer offset), a negative
variance, another parametrization or basis size with a θ of the matching shape. What lies
beyond the bounds the vehicle drops; what lies within them it applies, and flies on.

Each of ``--flights`` flights of ``--laps`` laps (setup A, ``--framework``, seeds 0, 1, …) runs
through ``uwb_ibe.flight.fly_to_dir`` into its own directory. Printed: the absurd replies sent,
the flights that wrote metrics.json (all must), those that ended diverged (their metrics.json
holds the laps before and the reason), the replies the vehicles dropped as outside the protocol,
and the machine. Not a test: it prints.

    .venv/bin/python -m benchmarks.absurd_replies [--flights 20] [--laps 10] [--per-lap 50] [--values all]
"""
from __future__ import annotations

import argparse
import json
import logging
import tempfile
from pathlib import Path

import numpy as np

from uwb_ibe.offboard.server import OffboardServer
from uwb_ibe.protocol.codec import decode, encode
from uwb_ibe.protocol.limits import MAX_BARO_OFFSET_M, MAX_RANGE_BIAS_M, MAX_VARIANCE_M2
from uwb_ibe.protocol.messages import make_message
from uwb_ibe.api import single_threaded_blas


#: the absurd variants whose values lie within the protocol's bounds (the vehicle applies them)
WITHIN_BOUNDS = (2, 4, 7, 10)
BEYOND_BOUNDS = tuple(k for k in range(12) if k not in WITHIN_BOUNDS)


def absurd_body(body: dict, rng, kinds=tuple(range(12))) -> dict:
    """One absurd variant of a bias_update ``body`` (see the module doc), of one of ``kinds``."""
    mean, var = np.asarray(body["theta_mean"]), np.asarray(body["theta_var"])
    kind = int(rng.choice(kinds))
    if kind == 0:
        return {**body, "theta_mean": mean + 1e300}
    if kind == 1:
        return {**body, "theta_mean": np.full_like(mean, MAX_RANGE_BIAS_M * (1 + 1e-9))}
    if kind == 2:
        return {**body, "theta_mean": np.full_like(mean, 0.998 * MAX_RANGE_BIAS_M) * rng.choice([-1.0, 1.0])}
    if kind == 3:
        return {**body, "theta_var": var + 1e300}
    if kind == 4:
        return {**body, "theta_var": np.full_like(var, 0.996 * MAX_VARIANCE_M2)}
    if kind == 5:
        return {**body, "theta_var": -np.abs(var) - 1.0}
    if kind == 6:
        return {**body, "baro_offset": float(rng.choice([1e6, 1e300, -1e5]))}
    if kind == 7:
        return {**body, "baro_offset": 0.9999 * MAX_BARO_OFFSET_M}
    if kind == 8:
        return {**body, "variance_floor": float(rng.choice([1e300, MAX_VARIANCE_M2 + 1.0]))}
    if kind == 9:
        n = int(body["n_basis"]) + 1
        return {**body, "n_basis": n, "theta_mean": np.zeros((mean.shape[0], n)), "theta_var": np.ones((mean.shape[0], n))}
    if kind == 10:
        n = int(body["n_basis"]) | 1   # odd: a valid Fourier basis size
        return {**body, "parametrization": "fourier", "n_basis": n, "theta_mean": np.full((mean.shape[0], n), 1.0),
                "theta_var": np.ones((mean.shape[0], n))}
    return {**body, "theta_mean": mean[:-1], "theta_var": var[:-1]}   # one anchor short


class AbsurdServer(OffboardServer):
    """An OffboardServer that sends ``per_lap`` absurd variants of each bias_update before it."""

    def __init__(self, *args, per_lap: int = 50, seed: int = 0, kinds=tuple(range(12)), **kwargs):
        super().__init__(*args, **kwargs)
        self.per_lap, self.rng, self.sent, self.kinds = per_lap, np.random.default_rng(seed), 0, kinds
        self._identity = None

    def handle(self, frames, peer=None, identity=None):
        reply = super().handle(frames, peer, identity)
        msg = decode(reply) if reply is not None else None
        if msg is not None and msg["type"] == "bias_update" and self._identity is not None:
            for _ in range(self.per_lap):
                self.transport.send(self._identity, encode(make_message(
                    "bias_update", "server", msg["seq"], absurd_body(msg["body"], self.rng, self.kinds), re=msg["re"])))
                self.sent += 1
        return reply


def main(argv=None) -> int:
    single_threaded_blas()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--flights", type=int, default=20)
    ap.add_argument("--laps", type=int, default=10)
    ap.add_argument("--per-lap", type=int, default=50)
    ap.add_argument("--framework", default="mc")
    ap.add_argument("--values", choices=("beyond", "within", "all"), default="all",
                    help="the absurd replies' values: beyond the protocol's bounds (the vehicle must drop them "
                         "and fly every lap), within them (it applies them and may be lost), or both")
    args = ap.parse_args(argv)
    kinds = {"beyond": BEYOND_BOUNDS, "within": WITHIN_BOUNDS, "all": tuple(range(12))}[args.values]
    import threading

    from benchmarks.closed_loop import machine
    from uwb_ibe.sim.scenario import load_scenario
    from uwb_ibe.flight import FlightDiverged, fly_to_dir

    logging.getLogger("uwb_ibe.onboard").setLevel(logging.ERROR)   # the vehicle says each refusal; counted below
    srv = AbsurdServer("tcp://127.0.0.1:*", per_lap=args.per_lap, kinds=kinds)
    original = srv.transport.recv

    def recv(timeout_ms):   # remember who asks: the absurd replies go to that vehicle
        got = original(timeout_ms)
        if got is not None:
            srv._identity = got[0]
        return got

    srv.transport.recv = recv
    stop = threading.Event()
    thread = threading.Thread(target=srv.serve, args=(stop,), daemon=True)
    thread.start()
    sc = load_scenario("A")
    written = diverged = degraded = complete = 0
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for seed in range(args.flights):
                out = Path(tmp) / f"seed{seed}"
                try:
                    fly_to_dir(sc, args.framework, args.laps, seed, out, server=srv.endpoint, timeout_s=30.0,
                               vehicle_id=f"absurd-{seed}")
                except FlightDiverged:
                    diverged += 1
                if (out / "metrics.json").exists():
                    written += 1
                    doc = json.loads((out / "metrics.json").read_text())
                    degraded += sum(1 for r in doc["iterations"] if r.get("degraded"))
                    complete += len(doc["iterations"]) == args.laps and "diverged" not in doc
                print(f"  flight {seed + 1}/{args.flights}: {srv.sent} absurd replies so far", flush=True)
    finally:
        stop.set()
        thread.join(10)
        srv.close()
    print(f"machine: {machine()}")
    print(f"{srv.sent} absurd replies ({args.values} the bounds) to {args.flights} flights of {args.laps} "
          f"{args.framework} laps (setup A); metrics.json written by {written} of {args.flights}; {complete} flew "
          f"every lap; {diverged} ended diverged; "
          f"{degraded} laps degraded (no θ applied after them)")
    return 0 if written == args.flights else 1


if __name__ == "__main__":
    raise SystemExit(main())
