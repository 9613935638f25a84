"""Learn bias profiles over a few laps against a server, and plot them against the truth.

A loopback server in this process, a vehicle flying the ``mc`` framework (the server learns from
the true range errors) through the link, then the learned mean ± std profile of every anchor
against the simulator's true range-error profile (Fig. 2-2 style).

    python examples/plot_profiles.py [--laps 3] [--framework mc] [--out profiles.png]
"""
import argparse
from pathlib import Path

import uwb_ibe


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--laps", type=int, default=3)
    ap.add_argument("--framework", default="mc", help="an offboard framework: mc, ribe, ...")
    ap.add_argument("--out", type=Path, default=Path("profiles.png"))
    args = ap.parse_args(argv)

    scenario = uwb_ibe.load_scenario("A")
    with uwb_ibe.local_server() as endpoint:
        result = uwb_ibe.fly(scenario, args.framework, args.laps, seed=0, server=endpoint, timeout_s=60)
    uwb_ibe.plot_profiles(scenario, {args.framework: result.bias}, args.out,
                          title=f"setup A: {args.framework} after {args.laps} laps")
    last = result.iterations[-1]
    print(f"lap {last['iteration']}: MAE ξ {last['mae_xi']:.3f} m; wrote {args.out}")


if __name__ == "__main__":
    main()
