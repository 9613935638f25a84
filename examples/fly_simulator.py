"""Fly laps of a shipped scenario in the simulator through the vehicle runner, by hand.

The same parts `uwb-ibe onboard fly` wires together (uwb_ibe/flight.py), built one by one: the
simulated world as a sensor source, an estimator from the framework registry, the controller,
and the runner; each lap is evaluated against the simulator's truth.

    python examples/fly_simulator.py [--setup A] [--framework base] [--laps 2] [--seed 0]
"""
import argparse

from onboard.controller import ControllerConfig, PathFollowingController
from onboard.estimators import make_estimator
from onboard.runner import VehicleRunner
from protocol.path import ReferencePath
from sim.evaluation import lap_metrics
from sim.scenario import load_scenario
from sim.world import World
from uwb_ibe.flight import estimator_config_for
from uwb_ibe.sim_source import SimulatorSource


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--setup", default="A")
    ap.add_argument("--framework", default="base", help="an onboard framework (base, robust, sbe, ...)")
    ap.add_argument("--laps", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    scenario = load_scenario(args.setup)
    path = ReferencePath(scenario.waypoints)
    world = World(scenario, path, args.seed)                      # the plant and its sensors
    estimator = make_estimator(args.framework, path, scenario.anchor_positions,
                               estimator_config_for(scenario), position=world.position)
    controller = PathFollowingController(path, ControllerConfig(reference_speed=scenario.reference_speed),
                                         eta=estimator.eta)
    runner = VehicleRunner(path, estimator, controller, framework=args.framework)

    def evaluate(row, log):  # evaluation is the caller's: the runner hands over each lap's log
        row.update(lap_metrics(path, log["est_position"], log["est_velocity"],
                               log["true_position"], log["true_velocity"]))

    result = runner.run(SimulatorSource(world), args.laps, on_lap_log=evaluate)
    for row in result.iterations:
        print(f"lap {row['iteration']}: {row['duration_s']:.2f} s, {row['n_range']} ranges, "
              f"MAE p {row['mae_p']:.3f} m, MAE ξ {row['mae_xi']:.3f} m")
    print(f"{result.sim_time_s:.1f} s simulated in {result.wall_time_s:.1f} s")


if __name__ == "__main__":
    main()
