"""Fly laps of a shipped scenario in the simulator, and print each lap's error against the truth.

The library API (``import uwb_ibe``, docs/api.md): a scenario by name, a flight with a framework
of the registry — one that learns offboard gets a loopback server in this process — and one
metrics row per lap as it ends.

    python examples/fly_simulator.py [--setup A] [--framework base] [--laps 2] [--seed 0]
"""
import argparse

import uwb_ibe


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--setup", default="A")
    ap.add_argument("--framework", default="base", help="a framework of the registry (base, sbe, ribe, mc, ...)")
    ap.add_argument("--laps", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    scenario = uwb_ibe.load_scenario(args.setup)
    result = uwb_ibe.fly(scenario, args.framework, args.laps, args.seed)
    for row in result.iterations:
        print(f"lap {row['iteration']}: {row['duration_s']:.2f} s, {row['n_range']} ranges, "
              f"MAE p {row['mae_p']:.3f} m, MAE ξ {row['mae_xi']:.3f} m")
    print(f"{result.sim_time_s:.1f} s simulated in {result.wall_time_s:.1f} s")


if __name__ == "__main__":
    main()
