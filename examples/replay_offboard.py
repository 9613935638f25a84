"""Record a simulated flight to disk, then run the server's pipeline over the recorded laps.

The recorded flight is the on-disk lap-log format (protocol/README.md, section 8) that a real
vehicle writes too; ``uwb_ibe.replay_offboard`` runs one server session over it without a
socket and writes θ, the range errors, the MAP trajectories and the diagnostics per lap.

    python examples/replay_offboard.py [--laps 2] [--framework ribe] [--out replay-example]
"""
import argparse
from pathlib import Path

import uwb_ibe


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--laps", type=int, default=2)
    ap.add_argument("--framework", default="ribe", help="an offboard pipeline: mc, ribe, ribe-var, ribe-const, ibe")
    ap.add_argument("--out", type=Path, default=Path("replay-example"))
    args = ap.parse_args(argv)

    logs = args.out / "logs"
    flight = uwb_ibe.fly("A", "base", args.laps, seed=0, save_logs=logs)   # the recording
    print(f"recorded {len(flight.iterations)} laps: {sum(r['n_range'] for r in flight.iterations)} ranges")
    for s in uwb_ibe.replay_offboard(logs, args.framework, args.out / "replay"):
        d = s["diagnostics"]
        extra = f", MAP median error {d['map_position_error_median']:.3f} m" if "map_position_error_median" in d else ""
        print(f"lap {s['iteration']}: {s['status']}{extra}, {s['timings'].get('total', 0.0):.2f} s")
    print(f"wrote {args.out / 'replay'}")


if __name__ == "__main__":
    main()
