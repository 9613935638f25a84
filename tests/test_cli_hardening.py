"""The command line against what a user may type: every
mistake is one line and a non-zero exit before anything runs, never a traceback, and outputs
are checked before the work that would fill them."""
import json
import subprocess
from pathlib import Path

import pytest

from tests.util import EXE


# ---------------------------------------------------------------- laps given to replay, options
@pytest.fixture(scope="module")
def two_flights(tmp_path_factory):
    """The lap files of two short flights (3 and 2 laps), read only by the tests."""
    from uwb_ibe.sim.scenario import load_scenario
    from uwb_ibe.flight import fly

    sc = load_scenario("A")
    root = tmp_path_factory.mktemp("flights")
    a, b = root / "a", root / "b"
    fly(sc, "base", 3, seed=0, save_logs=a)
    fly(sc, "base", 2, seed=1, save_logs=b)
    return a, b


@pytest.mark.slow
def test_replay_refuses_mixed_duplicated_or_corrupt_laps_before_writing_anything(tmp_path, two_flights):
    """Laps of two flights mixed, a file given twice, a corrupt 3rd lap: each is one line,
    exit 1, and nothing is written (no lap reported `updated` that was never processed, no
    diagnostics of laps 1–2 lost)."""
    a, b = two_flights
    cases = {
        "mixed": ([*sorted(a.glob("lap_*.msgpack")), *sorted(b.glob("lap_*.msgpack"))], "both hold lap 1"),
        "twice": ([a / "lap_0001.msgpack", a / "lap_0002.msgpack", a / "lap_0001.msgpack"], "is given twice"),
    }
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    for f in a.iterdir():
        (corrupt / f.name).write_bytes(f.read_bytes())
    (corrupt / "lap_0003.msgpack").write_bytes((corrupt / "lap_0003.msgpack").read_bytes()[:1000])
    cases["corrupt"] = (sorted(corrupt.glob("lap_*.msgpack")), "lap_0003.msgpack")
    for name, (files, needle) in cases.items():
        out = tmp_path / f"out-{name}"
        res = subprocess.run([EXE, "offboard", "replay", *map(str, files), "--hello", str(a / "hello.msgpack"),
                              "--framework", "mc", "--out", str(out)], capture_output=True, text=True, timeout=120)
        assert res.returncode == 1 and needle in res.stderr and "Traceback" not in res.stderr, (name, res.stderr)
        assert not out.exists() or not any(out.iterdir()), name


@pytest.mark.slow
def test_replay_takes_laps_in_lap_order_and_writes_as_it_goes(tmp_path, two_flights):
    from uwb_ibe.offboard.replay import replay
    from uwb_ibe.protocol.logfiles import read_message

    a, _ = two_flights
    hello = read_message(a / "hello.msgpack", "hello")["body"]
    files = sorted(a.glob("lap_*.msgpack"))
    seen = []

    def progress(summary):
        seen.append(json.loads((tmp_path / "out" / "diagnostics.json").read_text()))

    summaries = replay(hello, files[::-1], tmp_path / "out", framework="mc", progress=progress)
    assert [s["iteration"] for s in summaries] == [1, 2, 3] and all(s["status"] == "updated" for s in summaries)
    assert [len(d) for d in seen] == [1, 2, 3]  # diagnostics.json holds every lap done so far
    # a second replay into the same directory replaces the first's outputs
    replay(hello, files[:1], tmp_path / "out", framework="mc")
    assert sorted(p.name for p in (tmp_path / "out").glob("theta_*.npz")) == ["theta_0001.npz"]


@pytest.mark.parametrize("rows, n_basis, needle", [
    ("0,0,1\n1,0,1\n1,1,1\n", 50, "hello.anchors needs at least 4 rows"),
    ("0,0,1\n1,0,1\n1,1,1\nnan,0,1\n", 50, "hello.anchors must be finite"),
    ("0,0,1\n1,0,1\n1,1,1\n0,1,2\n", 100000, "hello.n_basis must be <= 256"),
])
def test_replay_refuses_a_bad_csv_hello_with_one_line(tmp_path, two_flights, rows, n_basis, needle):
    a, _ = two_flights
    (tmp_path / "anchors.csv").write_text(rows)
    (tmp_path / "waypoints.csv").write_text("0,0,1\n2,0,1\n2,2,1\n0,2,1\n")
    res = subprocess.run([EXE, "offboard", "replay", str(a / "lap_0001.msgpack"), "--anchors", str(tmp_path / "anchors.csv"),
                          "--waypoints", str(tmp_path / "waypoints.csv"), "--framework", "mc", "--n-basis", str(n_basis),
                          "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert res.returncode == 1 and needle in res.stderr and "Traceback" not in res.stderr, res.stderr


@pytest.mark.parametrize("args, needle", [
    (["onboard", "fly", "--framework", "mc", "--server", "garbage"], "is not a ZeroMQ endpoint"),
    (["onboard", "fly", "--framework", "mc", "--server", "tcp://127.0.0.1:*"], "not '*'"),
    (["onboard", "fly", "--seed", "-1"], "--seed"),
    (["onboard", "fly", "--vehicle-id", "v" * 129], "must be 1 to 128 characters, got 129"),
    (["onboard", "replay", ".", "--vehicle-id", ""], "must be 1 to 128 characters, got 0"),
    (["offboard", "serve", "--max-message", str(2 ** 62)], "--max-message"),
    (["offboard", "serve", "--bind", "tcp://127.0.0.1:93827"], "port 93827 is not in 1–65535"),
    (["compare", "--frameworks", ","], "names no framework"),
    (["results", "--scale", "nan"], "not a finite number"),
    (["import", "csv", ".", "--out", "x", "--airborne-above", "nan"], "not a finite number"),
])
def test_a_mistyped_option_is_one_line_before_anything_runs(tmp_path, args, needle):
    """Each of these is one line, not a traceback (and the port is not silently another one)."""
    from click.testing import CliRunner

    from uwb_ibe.cli import main

    takes_out = args[0] in ("onboard", "compare", "results") and "--out" not in args
    res = CliRunner().invoke(main, [*args, *(["--out", str(tmp_path / "out")] if takes_out else [])])
    assert res.exit_code == 2 and needle in res.output and "Traceback" not in res.output, res.output


def test_results_page_only_needs_runs(tmp_path):
    from click.testing import CliRunner

    from uwb_ibe.cli import main

    res = CliRunner().invoke(main, ["results", "--page-only", "--out", str(tmp_path)])
    assert res.exit_code == 1 and "no runs in" in res.output and not (tmp_path / "results.md").exists()


@pytest.mark.parametrize("command", [
    ["onboard", "fly", "--iterations", "1", "--out", "{bad}"],
    ["onboard", "fly", "--iterations", "1", "--save-logs", "{bad}"],
    ["compare", "--iterations", "1", "--seeds", "1", "--out", "{bad}"],
    ["results", "--out", "{bad}"],
    ["keys", "generate", "{bad}"],
])
def test_an_output_that_cannot_be_made_is_refused_before_the_work(tmp_path, command):
    """An --out under a regular file is refused before the flight, not found after it."""
    from click.testing import CliRunner

    from uwb_ibe.cli import main

    (tmp_path / "file").write_text("not a directory")
    bad = str(tmp_path / "file" / "out")
    res = CliRunner().invoke(main, [c.replace("{bad}", bad) for c in command])
    assert res.exit_code != 0 and "Traceback" not in res.output, res.output
    assert ("cannot write" in res.output or "cannot" in res.output), res.output


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc, where the permission bits say "
                    "writable to root and nothing can be made")
@pytest.mark.parametrize("option", ["--out", "--save-logs"])
def test_an_output_where_nothing_can_be_made_is_refused_before_the_flight(option):
    """/proc passes the permission check for root, yet no directory can be made there: a flight
    told to write there is refused before it flies, with one line naming the place."""
    from click.testing import CliRunner

    from uwb_ibe.cli import main

    res = CliRunner().invoke(main, ["onboard", "fly", "--iterations", "1", option, "/proc/uwb-ibe-out"])
    assert res.exit_code == 2 and "Traceback" not in res.output, res.output
    assert "cannot write to '/proc/uwb-ibe-out'" in res.output and "laps" not in res.output, res.output


def test_save_logs_refuses_an_old_flights_directory(tmp_path, two_flights):
    """--save-logs into an old flight's directory is refused: its stale laps would sit beside the new."""
    from click.testing import CliRunner

    from uwb_ibe.cli import main

    a, _ = two_flights
    res = CliRunner().invoke(main, ["onboard", "fly", "--iterations", "1", "--save-logs", str(a), "--out",
                                    str(tmp_path / "out")])
    assert res.exit_code == 2 and "already holds a recorded flight (3 lap files)" in res.output, res.output
