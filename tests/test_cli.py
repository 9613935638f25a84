"""The command line: metrics.json and clear one-line errors for bad scenario files."""
import json
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from uwb_ibe.cli import main

VALID_ANCHORS = "\n".join(f"[[anchors]]\nposition = [{x}, {y}, 1.0]" for x, y in [(0, 0), (5, 0), (5, 5), (0, 5)])
VALID_PATH = "[path]\nwaypoints = [[1,1,1],[3,1,1],[3,3,1],[1,3,1]]\n"


@pytest.mark.parametrize("text, needle", [
    ("this is = = not toml", "not valid TOML"),
    ('name = "x"\n' + VALID_ANCHORS, "path"),
    ('name = "x"\n[path]\nwaypoints = [[1,1,1],[3,1,1],[3,3,1]]\n' + VALID_ANCHORS, "at least 4"),
    ('name = "x"\n' + VALID_PATH + VALID_ANCHORS.rsplit("[[anchors]]", 1)[0], "at least 4 anchors"),
    ('name = "x"\n' + VALID_PATH.replace("1.0", "1") + VALID_ANCHORS.replace("1.0]", '"high"]', 1), "anchors[0].position"),
    ('name = "x"\n' + VALID_PATH + "reference_speed = \"fast\"\n" + VALID_ANCHORS, "reference_speed"),
])
def test_malformed_scenario_one_line_error(tmp_path, text, needle):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    res = CliRunner().invoke(main, ["onboard", "fly", "--setup", str(f), "--iterations", "1", "--out", str(tmp_path)])
    assert res.exit_code != 0
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1, res.output
    assert lines[0].startswith("Error: scenario") and needle in lines[0], lines[0]
    assert "Traceback" not in res.output
    assert not (tmp_path / "metrics.json").exists()


def test_console_script_error_has_no_traceback(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[path\n")
    exe = Path(sys.executable).parent / "uwb-ibe"
    proc = subprocess.run([str(exe), "onboard", "fly", "--setup", str(f)], capture_output=True, text=True)
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and "not valid TOML" in proc.stderr


def test_unknown_setup_names_the_shipped_ones():
    res = CliRunner().invoke(main, ["onboard", "fly", "--setup", "Z"])
    shipped = sorted(p.stem for p in (Path(__file__).resolve().parent.parent / "sim" / "scenarios").glob("*.toml"))
    assert res.exit_code != 0 and ", ".join(shipped) in res.output and "A, A-real" in res.output


def test_fly_writes_metrics(tmp_path):
    res = CliRunner().invoke(main, ["onboard", "fly", "--setup", "A", "--framework", "truth",
                                    "--iterations", "1", "--seed", "4", "--out", str(tmp_path), "--quiet"])
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "metrics.json").read_text())
    assert doc["schema"] == "uwb-ibe/metrics/1"
    assert (doc["framework"], doc["setup"], doc["seed"]) == ("truth", "A", 4)
    (row,) = doc["iterations"]
    assert row["iteration"] == 1
    for key in ("duration_s", "n_range", "mae_p", "mae_v", "mae_xi", "mae_xi_dot"):
        assert isinstance(row[key], (int, float)) and row[key] >= 0
    assert doc["sim_time_s"] == pytest.approx(row["duration_s"])
    assert doc["wall_time_s"] > 0


def _commands(group, prefix=()):
    """Every (path, command) of the click tree below ``group``."""
    import click

    for name, cmd in group.commands.items():
        yield prefix + (name,), cmd
        if isinstance(cmd, click.Group):
            yield from _commands(cmd, prefix + (name,))


def test_every_command_and_option_has_help():
    """Walks the whole command tree: each command's --help works and says what it does, and
    every option of every command has a help text (a new option without one fails here)."""
    import click

    paths = [p for p, _ in _commands(main)]
    assert ("onboard", "fly") in paths and ("offboard", "replay") in paths and ("keys", "generate") in paths
    assert len(paths) >= 10  # with the group itself, the 11 the help must cover
    for path, cmd in [((), main), *_commands(main)]:
        res = CliRunner().invoke(main, [*path, "--help"])
        assert res.exit_code == 0 and "Usage" in res.output, path
        assert (cmd.help or "").strip(), f"{' '.join(path)} has no help text"
        for param in cmd.params:
            if isinstance(param, click.Option) and not param.hidden and param.name != "help":
                assert (param.help or "").strip(), f"{' '.join(path)} {param.opts[0]} has no help text"


#: every top-level command and group of ``uwb-ibe``, written out: one dropped from registration fails
TOP_LEVEL_COMMANDS = {"onboard", "offboard", "keys", "demo", "compare", "results", "calibrate", "analyse", "tune",
                      "import"}
ROOT = Path(__file__).resolve().parents[1]


def _listed(module: str, *path: str) -> set:
    """The command names in the Commands: section of ``python -m MODULE PATH... --help``, run in a
    process of its own from the repository root (as the package is started, not as a test imports it)."""
    import os

    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)}
    proc = subprocess.run([sys.executable, "-m", module, *path, "--help"], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Commands:\n" in proc.stdout, proc.stdout
    section = proc.stdout.split("Commands:\n", 1)[1]
    return {line.split()[0] for line in section.splitlines() if line.startswith("  ") and line[2:3] != " "}


def test_every_command_is_registered_and_listed_by_help():
    """The top-level commands are exactly the expected ones; `python -m uwb_ibe --help` and
    `python -m uwb_ibe.cli --help` list every one of them, and each group's --help lists every
    subcommand the group has."""
    import click

    assert set(main.commands) == TOP_LEVEL_COMMANDS
    assert _listed("uwb_ibe") == set(main.commands)
    assert _listed("uwb_ibe.cli") == set(main.commands)
    groups = {name: cmd for name, cmd in main.commands.items() if isinstance(cmd, click.Group)}
    assert set(groups) == {"onboard", "offboard", "keys", "analyse", "import"}
    for name, group in groups.items():
        assert group.commands, name
        assert _listed("uwb_ibe", name) == set(group.commands), name


@pytest.mark.parametrize("flag, level", [("-q", "WARNING"), ("-v", "DEBUG"), (None, "INFO")])
def test_verbosity_flags_set_the_log_level(flag, level):
    import logging

    res = CliRunner().invoke(main, ([flag] if flag else []) + ["keys", "--help"])
    assert res.exit_code == 0
    for name in ("uwb_ibe.onboard", "uwb_ibe.offboard", "uwb_ibe"):
        assert logging.getLevelName(logging.getLogger(name).level) == level


def test_offboard_replay_with_csv_anchors_and_waypoints(tmp_path):
    """The replay route for a real vehicle's logs: geometry from two CSV files, no hello."""
    import numpy as np

    from uwb_ibe.sim.scenario import load_scenario
    from uwb_ibe.flight import fly

    sc = load_scenario("A")
    logs = tmp_path / "logs"
    fly(sc, "base", 1, seed=0, save_logs=logs)
    (logs / "hello.msgpack").unlink()  # a real vehicle's logs may come without one
    np.savetxt(tmp_path / "anchors.csv", sc.anchor_positions, delimiter=",", header="x,y,z")
    np.savetxt(tmp_path / "waypoints.csv", sc.waypoints, delimiter=",")
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["offboard", "replay", str(logs / "lap_0001.msgpack"), "--framework", "mc",
                                    "--anchors", str(tmp_path / "anchors.csv"),
                                    "--waypoints", str(tmp_path / "waypoints.csv"), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "1 laps (1 updated)" in res.output
    theta = np.load(out / "theta_0001.npz")
    assert theta["theta_mean"].shape == (sc.n_anchors, 50) and str(theta["status"]) == "updated"
    # mc learned the true errors: the mean of every anchor's profile is near its mean error
    errors = np.load(out / "range_errors_0001.npz")
    for a in range(sc.n_anchors):
        assert abs(theta["theta_mean"][a].mean() - errors["error"][errors["anchor"] == a].mean()) < 0.05
    # without a hello and without CSV files: one clear line
    res = CliRunner().invoke(main, ["offboard", "replay", str(logs / "lap_0001.msgpack")])
    assert res.exit_code != 0 and "give --hello FILE or --anchors/--waypoints" in res.output
    bad = tmp_path / "bad.csv"
    bad.write_text("1,2\n3,4\n")
    res = CliRunner().invoke(main, ["offboard", "replay", str(logs / "lap_0001.msgpack"), "--anchors", str(bad),
                                    "--waypoints", str(tmp_path / "waypoints.csv")])
    assert res.exit_code != 0 and "3 columns" in res.output and "Traceback" not in res.output
    # the CSV route takes tuning: a smaller prior weight N_sub moves θ towards the lap's errors
    # (the RLS prior Π₀⁻¹ = N_sub·UUᵀ), an unknown key gets one line
    geometry = ["--anchors", str(tmp_path / "anchors.csv"), "--waypoints", str(tmp_path / "waypoints.csv")]
    res = CliRunner().invoke(main, ["offboard", "replay", str(logs / "lap_0001.msgpack"), "--framework", "mc", *geometry,
                                    "--set", "n_prior_samples=5", "--out", str(tmp_path / "out5")])
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(main, ["offboard", "replay", str(logs / "lap_0001.msgpack"), "--framework", "mc", *geometry,
                                    "--set", "n_prior_samples=1000", "--out", str(tmp_path / "out1000")])
    assert res.exit_code == 0, res.output
    light = np.load(tmp_path / "out5" / "theta_0001.npz")["theta_mean"]
    heavy = np.load(tmp_path / "out1000" / "theta_0001.npz")["theta_mean"]
    spread = lambda th: np.abs(th - th.mean(axis=1, keepdims=True)).mean()  # noqa: E731
    assert spread(light) > 2 * spread(heavy)
    res = CliRunner().invoke(main, ["offboard", "replay", str(logs / "lap_0001.msgpack"), "--framework", "mc", *geometry,
                                    "--set", "n_prior_sample=5", "--out", str(tmp_path / "outx")])
    assert res.exit_code != 0 and "n_prior_sample" in res.output and not (tmp_path / "outx").exists()


REALISTIC = (Path(__file__).resolve().parents[1] / "sim" / "scenarios" / "A-real.toml").read_text()


@pytest.mark.parametrize("old, new, needle", [
    ("uwb_rate = 70.0", "uwb_rate = -70.0", "sensors.uwb_rate must be > 0"),
    ("drop_probability = 0.1", "drop_probability = 1.5", "sensors.uwb.drop_probability must be < 1"),
    ("drop_probability = 0.1", "drop_probability = 1.0", "sensors.uwb.drop_probability must be < 1"),
    ("outlier_rate = 0.01", "outlier_rat = 0.01", "unknown key 'sensors.uwb.outlier_rat'"),
    ("outlier_scale = 0.12", "outlier_scale = -0.12", "sensors.uwb.outlier_scale must be >= 0 m"),
    ("nlos_correlation_length = 0.3", "nlos_correlation_length = 0", "nlos_correlation_length must be > 0 m"),
    ("lowpass_cutoff = 50.0", "lowpass_cutoff = 600.0", "sensors.imu.lowpass_cutoff must be below imu_rate / 2"),
    ("accel_bias_walk = 0.002", "accel_bias_walk = -1", "sensors.imu.accel_bias_walk must be >= 0"),
    ("random_tail = 0.05", "random_tail = 0.7", "random_tail must be < 0.5"),
    ("[sensors.uwb]", "[sensors.uwb]\noffset_range = [0.1, -0.1]", "offset_range must have lo <= hi"),
    ("orientation_axis = [1.0, 0.0, 0.0]", "orientation_axis = [0, 0, 0]", "orientation_axis must not be the zero vector"),
    ("[sensors]", "[sensors]\naccel_noise = 0.5", "give either sensors.accel_noise"),
    ("[vehicle]", '[[changes]]\nafter_lap = 3\nobstacle = "sofa"\nmove_by = [1, 0, 0]\n[vehicle]',
     "changes[0].obstacle 'sofa' is not an obstacle"),
    ("[vehicle]", '[[changes]]\nafter_lap = 0\nobstacle = "pillar"\nmove_by = [1, 0, 0]\n[vehicle]',
     "changes[0].after_lap must be a whole number of laps >= 1"),
    ("zero_barometer = true", "zero_barometer = 1", "vehicle.zero_barometer must be true or false"),
])
def test_malformed_realistic_key_one_line_error(tmp_path, old, new, needle):
    assert old in REALISTIC, old
    f = tmp_path / "bad.toml"
    f.write_text(REALISTIC.replace(old, new, 1))
    res = CliRunner().invoke(main, ["onboard", "fly", "--setup", str(f), "--iterations", "1", "--out", str(tmp_path)])
    assert res.exit_code != 0
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("Error: scenario") and needle in lines[0], res.output


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_non_finite_numbers_are_refused_where_a_range_is_checked(value):
    """A NaN passes every `>= min` comparison: --timeout nan once made the lockstep vehicle
    re-send lap 1 in a tight loop forever. Every numeric range option refuses it in one line."""
    from uwb_ibe.onboard.link import LinkClient

    for args in (["onboard", "fly", "--server", "tcp://127.0.0.1:1", "--timeout", value],
                 ["onboard", "replay", ".", "--timeout", value], ["results", "--scale", value]):
        res = CliRunner().invoke(main, args)
        assert res.exit_code == 2 and "is not a finite number" in res.output, (args, res.output)
    with pytest.raises(ValueError, match="finite number of seconds"):
        LinkClient("tcp://127.0.0.1:1", "v", {}, timeout_s=float(value))
