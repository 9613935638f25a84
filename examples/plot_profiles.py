"""Learn bias profiles over a few laps against a server, and plot them against the truth.

A loopback server in this process, a vehicle flying the `mc` framework (the server learns from
the true range errors) through the link, then the learned mean ± std profile of every anchor
against the simulator's true range-error profile (Fig. 2-2 style).

    python examples/plot_profiles.py [--laps 3] [--framework mc] [--out profiles.png]
"""
import argparse
from pathlib import Path

from onboard.link import LinkClient
from protocol.path import ReferencePath
from sim.bias_field import true_range_error_profile
from sim.scenario import load_scenario
from uwb_ibe.compare import local_server
from uwb_ibe.flight import fly, hello_body
from uwb_ibe.plots import plot_profiles


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--laps", type=int, default=3)
    ap.add_argument("--framework", default="mc", help="an offboard framework: mc, ribe, ...")
    ap.add_argument("--out", type=Path, default=Path("profiles.png"))
    args = ap.parse_args(argv)

    scenario = load_scenario("A")
    with local_server() as endpoint:
        link = LinkClient(endpoint, "example", hello_body(scenario, args.framework), timeout_s=60)
        try:
            result = fly(scenario, args.framework, args.laps, seed=0, link=link)
        finally:
            link.close()
    truth = true_range_error_profile(scenario, ReferencePath(scenario.waypoints))
    plot_profiles(truth, {args.framework: result.bias}, args.out,
                  title=f"setup A: {args.framework} after {args.laps} laps")
    last = result.iterations[-1]
    print(f"lap {last['iteration']}: MAE ξ {last['mae_xi']:.3f} m; wrote {args.out}")


if __name__ == "__main__":
    main()
