"""Importing recorded flights (uwb_ibe.recording, uwb_ibe.importing, `uwb-ibe import csv`): the
geometry helpers against analytic cases, a simulated flight written as CSV and imported against
the same flight's own logs, and every bad file answered with one line and nothing written."""

import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from uwb_ibe.protocol.tuning import VEHICLE_TUNING_KEYS
from uwb_ibe.onboard.sources import read_recorded_flight
from uwb_ibe.protocol.rotation import so3_exp
from uwb_ibe.sim.scenario import load_scenario
from uwb_ibe.cli import main
from uwb_ibe.flight import estimator_config_for, fly
from uwb_ibe.importing import attitude_from_accel, gate_passes, multilaterate
from uwb_ibe.onboard_replay import replay_flight
from uwb_ibe.protocol.ranging import reference_or_twr
from uwb_ibe.recording import RecordingError

HEADERS = {"imu.csv": "time_s,ax_mps2,ay_mps2,az_mps2,gx_radps,gy_radps,gz_radps", "uwb.csv": "time_s,anchor_id,range_m",
           "tdoa.csv": "time_s,anchor_a,anchor_b,diff_m",
           "baro.csv": "time_s,altitude_m", "groundtruth.csv": "time_s,x_m,y_m,z_m,qw,qx,qy,qz",
           "anchors.csv": "id,x_m,y_m,z_m"}
ID0 = 20  # the CSV's anchor ids are 20, 21, ... (not the indices)
PROFILE = Path(__file__).resolve().parent.parent / "profiles" / "crazyflie-loco-flowdeck.toml"


def export_csv(recording: Path, out: Path) -> None:
    """Our own writer of the documented CSV layout, from a flight's --save-logs directory."""
    hello, logs = read_recorded_flight(recording)
    out.mkdir(parents=True, exist_ok=True)

    def cat(k):
        return np.concatenate([g[k] for g in logs])

    ref = np.concatenate([reference_or_twr(g) for g in logs])
    # a TDOA flight's ranges are differences, tdoa.csv: time, A, B, ‖p − p_B‖ − ‖p − p_A‖
    ranges = ({"tdoa.csv": np.column_stack([cat("range_time"), ref + ID0, cat("range_anchor") + ID0, cat("range")])}
              if np.any(ref >= 0) else
              {"uwb.csv": np.column_stack([cat("range_time"), cat("range_anchor") + ID0, cat("range")])})
    tables = {"imu.csv": np.column_stack([cat("imu_time"), cat("accel"), cat("gyro")]), **ranges,
              "baro.csv": np.column_stack([cat("baro_time"), cat("baro_altitude")]),
              "groundtruth.csv": np.column_stack([cat("est_time"), cat("true_position"), cat("true_quaternion")]),
              "anchors.csv": np.column_stack([np.arange(len(hello["anchors"])) + ID0, hello["anchors"]])}
    for name, data in tables.items():
        np.savetxt(out / name, data, delimiter=",", header=HEADERS[name], comments="", fmt="%.17g")


def test_multilateration_recovers_a_point_from_exact_ranges():
    rng = np.random.default_rng(0)
    anchors = rng.uniform(-5, 5, (6, 3))
    p = np.array([1.0, -0.5, 1.2])
    idx = np.arange(6).repeat(3)
    np.testing.assert_allclose(multilaterate(anchors, idx, np.linalg.norm(anchors[idx] - p, axis=1)), p, atol=1e-9)


@pytest.mark.parametrize("roll,pitch", [(0.0, 0.0), (0.2, -0.1), (-0.3, 0.25)])
def test_attitude_from_accel_recovers_roll_and_pitch(roll, pitch):
    R = so3_exp(np.array([0.0, pitch, 0.0])) @ so3_exp(np.array([roll, 0.0, 0.0]))  # yaw 0
    f = R.T @ np.array([0.0, 0.0, 9.81])  # specific force at rest, body frame
    np.testing.assert_allclose(attitude_from_accel(f), R, atol=1e-12)


def test_gate_passes_on_a_circle_in_one_direction():
    t = np.arange(0, 30, 0.01)
    w = 2 * math.pi / 10.0  # one loop every 10 s
    p = np.stack([2 * np.cos(w * t), 2 * np.sin(w * t), np.ones_like(t)], axis=1)
    # starting and ending at the gate: the start opens lap 1, the end closes lap 3
    np.testing.assert_allclose(gate_passes(t, p, [2.0, 0.0, 1.0], 0.5), [0.0, 10.0, 20.0, 29.99], atol=0.011)
    np.testing.assert_allclose(gate_passes(t, p[::-1], [2.0, 0.0, 1.0], 0.5), [0.0, 9.99, 19.99, 29.99], atol=0.011)
    # a loop with one pass the other way (a turn back through the gate) keeps the majority's
    back = np.concatenate([p[:1500], p[1500:1000:-1], p[1000:1500], p[1500:]])
    tb = np.arange(back.shape[0]) * 0.01
    got = gate_passes(tb, back, [2.0, 0.0, 1.0], 0.5)
    assert len(got) == 4 and np.all(np.diff(got) > 5.0)


def _assert_replays_like_own(directory, own_replays, cut: str):
    """The replays of an import against those of the flight's own --save-logs.

    cut "lap-times" (laps cut at the flight's own lap ends): base and ribe, every lap's MAE p
    within 10 % (the import counts n_prior_samples on the lap, which can differ a little from the
    simulator's nominal count).

    cut "gate" (laps cut where the truth passes the start): base every lap within 10 %; ribe lap 1
    (before any θ) within 10 %, and over laps 2– it learns on the import as on the own logs (mean
    MAE p below base's). Its later laps are not compared one by one: the gate opens lap 1 a few
    ms after the flight's lap (one range of ~750 left out), and RIBE's loop amplifies that through
    θ(1) (laps 2–6 of this flight up to 18.5 % apart; other seeds alike)."""
    got = {fw: [r["mae_p"] for r in replay_flight(directory, fw)["iterations"]][:len(own)]
           for fw, own in own_replays.items()}
    np.testing.assert_allclose(got["base"], own_replays["base"], rtol=0.10)
    if cut == "lap-times":
        np.testing.assert_allclose(got["ribe"], own_replays["ribe"], rtol=0.10)
        return
    np.testing.assert_allclose(got["ribe"][0], own_replays["ribe"][0], rtol=0.10)
    for runs in (got, own_replays):
        assert np.mean(runs["ribe"][1:]) < np.mean(runs["base"][1:])


def _own_lap_times(d) -> str:
    """The --lap-times of the flight's own laps: its first period's start and every lap's end."""
    _, laps = read_recorded_flight(d / "logs")
    t = [laps[0]["est_time"][0] - 0.005] + [lap["est_time"][-1] for lap in laps]
    return ",".join(f"{x:.6f}" for x in t)


@pytest.fixture(scope="module")
def own_replays(csv_flight):
    """Per-lap MAE p of the replays of the flight's own --save-logs, base and ribe."""
    _, d = csv_flight
    return {fw: [r["mae_p"] for r in replay_flight(d / "logs", fw)["iterations"]] for fw in ("base", "ribe")}


@pytest.fixture(scope="module")
def csv_flight(tmp_path_factory):
    """A 6-lap base flight on A-real (seed 2), its logs, and the same flight as CSV files."""
    d = tmp_path_factory.mktemp("flight")
    sc = load_scenario("A-real")
    fly(sc, "base", 6, 2, save_logs=d / "logs")
    export_csv(d / "logs", d / "csv")
    return sc, d


def _noise_settings(sc) -> list:
    """--set KEY=VALUE options for the noise model the simulated flight's estimator had."""
    c = estimator_config_for(sc)
    return [x for key in VEHICLE_TUNING_KEYS for x in ("--set", f"{key}={getattr(c, key)}")]


def _split(sc, d, cut: str) -> list:
    """The lap-splitting options of an import of the flight: --gate at the start, or --lap-times."""
    start = ",".join(str(x) for x in sc.waypoints[0] + sc.vehicle.start_offset)
    return ["--gate", start] if cut == "gate" else ["--lap-times", _own_lap_times(d)]


def _import(sc, d, out, *extra, cut="gate"):
    start = ",".join(str(x) for x in sc.waypoints[0] + sc.vehicle.start_offset)
    return CliRunner().invoke(main, ["import", "csv", str(d / "csv"), "--out", str(out), *_split(sc, d, cut),
                                     "--start-position", start, *_noise_settings(sc), *extra])


@pytest.mark.slow
def test_a_csv_flight_imports_and_replays_like_its_own_logs(csv_flight, own_replays, tmp_path):
    """Imported (its own waypoints, start and noise model given; cut at the gate, and at the
    flight's own lap times) and replayed with base and with ribe, the flight replays as its
    --save-logs do (``_assert_replays_like_own``; ribe's θ(1) depends on where its first MAP
    starts, which is why the session seeds the barometer offset from the lap itself)."""
    sc, d = csv_flight
    np.savetxt(tmp_path / "wp.csv", sc.waypoints, delimiter=",")
    res = _import(sc, d, tmp_path / "imp", "--waypoints", str(tmp_path / "wp.csv"))
    assert res.exit_code == 0, res.output
    assert "6 laps, 7 anchors, ground truth" in res.output
    hello, laps = read_recorded_flight(tmp_path / "imp")
    assert len(laps) == 6 and "true_position" not in laps[0]   # the truth is in the side file only
    _assert_replays_like_own(tmp_path / "imp", own_replays, "gate")
    res = _import(sc, d, tmp_path / "imp-times", "--waypoints", str(tmp_path / "wp.csv"), cut="lap-times")
    assert res.exit_code == 0, res.output
    _assert_replays_like_own(tmp_path / "imp-times", own_replays, "lap-times")
    # the ground truth of the side file is the flight's, at the estimator times
    with np.load(tmp_path / "imp" / "groundtruth.npz") as gt:
        _, flown = read_recorded_flight(d / "logs")
        t = np.concatenate([g["est_time"] for g in flown])
        p = np.concatenate([g["true_position"] for g in flown])
        k = np.searchsorted(t, gt["time"][100])
        np.testing.assert_allclose(gt["position"][100], p[k], atol=1e-9)


def _clock_reset(text: str) -> str:
    """The CSV ``text`` with the clock reset half way: the second half's stamps 50 s earlier."""
    head, *rows = text.rstrip("\n").split("\n")
    half = len(rows) // 2
    moved = [f"{float(r.split(',', 1)[0]) - 50.0:.6f},{r.split(',', 1)[1]}" for r in rows[half:]]
    return "\n".join([head, *rows[:half], *moved]) + "\n"


def _first_row(column: int, value: str):
    """The CSV text with the first data row's ``column`` replaced by ``value``."""
    def change(text: str) -> str:
        head, first, rest = text.split("\n", 2)
        cells = first.split(",")
        cells[column] = value
        return "\n".join([head, ",".join(cells), rest])
    return change


BAD = [
    ("uwb.csv", _first_row(2, "0"), "line 2: range_m 0 is not a distance in (0, 1000] m"),
    ("uwb.csv", _first_row(2, "-1.5"), "range_m -1.5 is not a distance"),
    ("uwb.csv", _first_row(2, "1e308"), "range_m 1e+308 is not a distance"),
    ("uwb.csv", _first_row(1, "20.5"), "anchor_id 20.5 is not a whole number"),
    ("anchors.csv", _first_row(0, "20.5"), "id 20.5 is not a whole number"),
    ("imu.csv", _first_row(1, "1e30"), "ax_mps2 1e+30 is outside"),
    ("imu.csv", _clock_reset, "time_s goes back from"),
    ("uwb.csv", _clock_reset, "time_s goes back from"),
    ("uwb.csv", lambda t: t.replace("anchor_id", "anchor"), "header must be time_s,anchor_id,range_m"),
    ("uwb.csv", lambda t: t.split("\n", 1)[0] + "\n", "no ranges"),
    ("uwb.csv", lambda t: t.replace(f",{ID0 + 3},", ",99,", 1), "anchor id 99 is not in"),
    ("imu.csv", lambda t: t.replace("\n", "\n0.5,nan,0,9.8,0,0,0\n", 1), "non-finite value"),
    ("imu.csv", None, "imu.csv: missing"),
    ("anchors.csv", lambda t: t.split("\n")[0] + "\n" + "\n".join(t.split("\n")[1:4]) + "\n", "at least 4 are needed"),
    ("imu.csv", lambda t: t[: len(t) // 2] + "0.1,2,x\n", "cannot read"),
    # valid files whose sensors cannot carry the onboard estimate: ranges to one anchor only
    ("uwb.csv", lambda t: "\n".join([t.split("\n")[0]] + [r for r in t.split("\n")[1:] if r.split(",")[1:2] == [str(ID0)]])
     + "\n", "the onboard estimate re-run over the recording diverged"),
]


@pytest.mark.parametrize("name, change, needle", BAD)
def test_bad_csv_files_get_one_line_and_nothing_is_written(csv_flight, tmp_path, name, change, needle):
    sc, d = csv_flight
    bad = tmp_path / "csv"
    bad.mkdir()
    for f in (d / "csv").iterdir():
        (bad / f.name).write_text(f.read_text())
    if change is None:
        (bad / name).unlink()
    else:
        (bad / name).write_text(change((bad / name).read_text()))
    res = CliRunner().invoke(main, ["import", "csv", str(bad), "--out", str(tmp_path / "o"), "--gate", "3,0,1.5"])
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code != 0 and len(lines) == 1 and needle in lines[0], res.output
    assert not (tmp_path / "o").exists() and not any(p.name.startswith(".o.") for p in tmp_path.iterdir())


# ------------------------------------------------------------------------------ Crazyflie
CF_TYPES = {"estAcceleration": (1, [("acc.x", "f"), ("acc.y", "f"), ("acc.z", "f")]),
            "estGyroscope": (2, [("gyro.x", "f"), ("gyro.y", "f"), ("gyro.z", "f")]),
            "estBarometer": (3, [("baro.asl", "f")]),
            "estDistance": (4, [("distance.id", "B"), ("distance.distance", "f")]),
            "estPose": (5, [("locSrv.x", "f"), ("locSrv.y", "f"), ("locSrv.z", "f"), ("locSrv.qx", "f"),
                            ("locSrv.qy", "f"), ("locSrv.qz", "f"), ("locSrv.qw", "f")]),
            "estTDOA": (6, [("idA", "B"), ("idB", "B"), ("distanceDiff", "f")])}


def export_crazyflie(recording: Path, out: Path, split: int = 2) -> list:
    """Our own encoder: a flight's --save-logs as Crazyflie event logs (g, deg/s, float32), in
    ``split`` files; returns their paths. Records in time order."""
    from uwb_ibe.crazyflie import encode_usdlog

    hello, logs = read_recorded_flight(recording)

    def cat(k):
        return np.concatenate([g[k] for g in logs])

    rec = []
    for t, a, g in zip(cat("imu_time"), cat("accel") / 9.81, np.rad2deg(cat("gyro"))):
        rec += [("estAcceleration", t, tuple(a)), ("estGyroscope", t, tuple(g))]
    rec += [("estBarometer", t, (z,)) for t, z in zip(cat("baro_time"), cat("baro_altitude"))]
    ref = np.concatenate([reference_or_twr(g) for g in logs])
    if np.any(ref >= 0):   # a TDOA flight: estTDOA (idA, idB, ‖p − p_B‖ − ‖p − p_A‖)
        rec += [("estTDOA", t, (int(a) + ID0, int(b) + ID0, r))
                for t, a, b, r in zip(cat("range_time"), ref, cat("range_anchor"), cat("range"))]
    else:
        rec += [("estDistance", t, (int(a) + ID0, r)) for t, a, r in zip(cat("range_time"), cat("range_anchor"), cat("range"))]
    q = cat("true_quaternion")
    rec += [("estPose", t, (*p, qq[1], qq[2], qq[3], qq[0])) for t, p, qq in zip(cat("est_time"), cat("true_position"), q)]
    rec.sort(key=lambda r: r[1])
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, part in enumerate(np.array_split(np.arange(len(rec)), split)):
        paths.append(out / f"log{k:02d}")
        paths[-1].write_bytes(encode_usdlog(CF_TYPES, [rec[i] for i in part]))
    a = np.asarray(hello["anchors"])
    np.savetxt(out / "anchors.csv", np.column_stack([np.arange(len(a)) + ID0, a]), delimiter=",",
               header=HEADERS["anchors.csv"], comments="", fmt="%.17g")
    return paths


def test_usdlog_encoder_and_decoder_agree():
    from uwb_ibe.crazyflie import decode_usdlog, encode_usdlog

    for version in (1, 2):
        data = encode_usdlog(CF_TYPES, [("estDistance", 0.5, (3, 2.25)), ("estBarometer", 0.75, (190.5,)),
                                        ("estDistance", 1.0, (4, 3.5))], version=version)
        ev = decode_usdlog(data)
        assert set(ev) == {"estDistance", "estBarometer"}
        np.testing.assert_array_equal(ev["estDistance"]["distance.id"], [3, 4])
        np.testing.assert_array_equal(ev["estDistance"]["distance.distance"], [2.25, 3.5])
        np.testing.assert_allclose(ev["estDistance"]["timestamp"], [0.5, 1.0])
        assert ev["estBarometer"]["baro.asl"][0] == 190.5


@pytest.mark.slow
def test_a_crazyflie_flight_imports_and_replays_like_its_own_logs(csv_flight, own_replays, tmp_path):
    """A simulated A-real flight written by our encoder (two files), imported (cut at the gate,
    and at the flight's own lap times) and replayed with base and ribe as the flight's own
    --save-logs replay (``_assert_replays_like_own``)."""
    sc, d = csv_flight
    paths = export_crazyflie(d / "logs", tmp_path / "cf")
    np.savetxt(tmp_path / "wp.csv", sc.waypoints, delimiter=",")
    start = ",".join(str(x) for x in sc.waypoints[0] + sc.vehicle.start_offset)
    for cut in ("gate", "lap-times"):
        res = CliRunner().invoke(main, ["import", "crazyflie", *map(str, paths), "--anchors",
                                        str(tmp_path / "cf" / "anchors.csv"), "--out", str(tmp_path / cut),
                                        *_split(sc, d, cut), "--start-position", start,
                                        "--waypoints", str(tmp_path / "wp.csv"), *_noise_settings(sc)])
        assert res.exit_code == 0, res.output
        _assert_replays_like_own(tmp_path / cut, own_replays, cut)


def _corrupt(kind, data):
    import struct
    import zlib

    if kind == "magic":
        return b"\x00" + data[1:]
    if kind == "truncated":
        return data[: len(data) // 2]
    if kind == "unknown id":  # a record with event id 99, CRC recomputed
        body = data[:-4] + struct.pack("<HQ", 99, 0)
        return body + struct.pack("<I", zlib.crc32(body))
    raise AssertionError(kind)


@pytest.mark.parametrize("kind, needle", [("magic", "not a Crazyflie event log"), ("truncated", "CRC-32 does not match"),
                                          ("unknown id", "unknown event id 99"), ("anchor", "anchor id 25 is not in"),
                                          ("no ranges", "no ranges (no estDistance or estTDOA events)")])
def test_bad_crazyflie_logs_get_one_line_and_nothing_is_written(tmp_path, kind, needle):
    from uwb_ibe.crazyflie import encode_usdlog

    records = [("estAcceleration", 0.001 * k, (0.0, 0.0, 1.0)) for k in range(5)]
    records += [("estGyroscope", 0.001 * k, (0.0, 0.0, 0.0)) for k in range(5)]
    records += [("estBarometer", 0.002, (190.0,))]
    if kind != "no ranges":
        records += [("estDistance", 0.003, (25 if kind == "anchor" else ID0, 2.0))]
    data = encode_usdlog(CF_TYPES, records)
    if kind in ("magic", "truncated", "unknown id"):
        data = _corrupt(kind, data)
    (tmp_path / "log00").write_bytes(data)
    np.savetxt(tmp_path / "anchors.csv", np.column_stack([np.arange(4) + ID0, np.eye(4, 3)]), delimiter=",",
               header=HEADERS["anchors.csv"], comments="", fmt="%.17g")
    res = CliRunner().invoke(main, ["import", "crazyflie", str(tmp_path / "log00"), "--anchors", str(tmp_path / "anchors.csv"),
                                    "--out", str(tmp_path / "o"), "--gate", "0,0,1"])
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code != 0 and len(lines) == 1 and needle in lines[0] and str(tmp_path / "log00") in lines[0], res.output
    assert not (tmp_path / "o").exists()


def test_a_cut_log_is_salvaged_to_its_whole_records(tmp_path, caplog):
    """A log cut off mid-record (a flat battery: no CRC at its end) is refused, naming
    --salvage; with --salvage decode_usdlog keeps exactly the whole records before the cut — the
    same events as the uncut log's first records — and says how many bytes it dropped."""
    import logging

    from uwb_ibe.crazyflie import decode_usdlog, encode_usdlog

    records = [("estDistance", 0.01 * k, (ID0 + k % 4, 2.0 + 0.01 * k)) for k in range(50)]
    data = encode_usdlog(CF_TYPES, records)
    record_size = 2 + 8 + 1 + 4                     # id, µs timestamp, B + f
    cut = data[:-4 - 20 * record_size - 7]          # 29 whole records and 8 bytes of the 30th
    with pytest.raises(RecordingError, match="--salvage"):
        decode_usdlog(cut, "cut")
    with caplog.at_level(logging.WARNING, logger="uwb_ibe.crazyflie"):
        ev = decode_usdlog(cut, "cut", salvage=True)
    whole = decode_usdlog(encode_usdlog(CF_TYPES, records[:29]))
    for k in whole["estDistance"]:
        np.testing.assert_array_equal(ev["estDistance"][k], whole["estDistance"][k])
    assert any("salvaged 29 whole records, dropped the last 8 bytes" in r.getMessage() for r in caplog.records)
    # an uncut log is read the same with or without --salvage
    full = decode_usdlog(data, salvage=True)
    np.testing.assert_array_equal(full["estDistance"]["distance.distance"],
                                  np.float32([r[2][1] for r in records]))   # float32 on the card


@pytest.mark.parametrize("event, values, needle", [
    ("estAcceleration", (float("nan"), 0.0, 1.0), "estAcceleration sample 2"),
    ("estAcceleration", (float("inf"), 0.0, 1.0), "estAcceleration sample 2"),
    ("estGyroscope", (1e30, 0.0, 0.0), "estGyroscope sample 2"),
    ("estDistance", (ID0, -1.0), "estDistance sample"),
    ("estPose", (float("nan"), 0.0, 1.0, 0.0, 0.0, 0.0, 1.0), "estPose sample"),
    ("estPose", (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), "is not a rotation"),
])
def test_a_crazyflie_log_value_that_is_not_finite_or_physical_is_refused_with_one_line(tmp_path, event, values, needle):
    """A NaN or infinite acceleration, a gyro of 1e30, a negative distance, a NaN pose or a
    zero quaternion in a Crazyflie log: one line naming the event and sample, nothing written
    (not NaN laps with exit 0, nor "SVD did not converge")."""
    from uwb_ibe.crazyflie import encode_usdlog

    good = {"estAcceleration": (0.0, 0.0, 1.0), "estGyroscope": (0.0, 0.0, 0.0), "estDistance": (ID0, 2.0),
            "estPose": (0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)}
    records = [(e, 0.001 * k, values if (e == event and k == 2) else v) for k in range(5) for e, v in good.items()]
    (tmp_path / "log00").write_bytes(encode_usdlog(CF_TYPES, records))
    np.savetxt(tmp_path / "anchors.csv", np.column_stack([np.arange(4) + ID0, np.eye(4, 3)]), delimiter=",",
               header=HEADERS["anchors.csv"], comments="", fmt="%.17g")
    res = CliRunner().invoke(main, ["import", "crazyflie", str(tmp_path / "log00"), "--anchors", str(tmp_path / "anchors.csv"),
                                    "--out", str(tmp_path / "o"), "--gate", "0,0,1"])
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code != 0 and len(lines) == 1 and needle in lines[0], res.output
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------------------ what real flights have
def test_drop_repeats_keeps_what_a_loop_over_the_stream_keeps():
    """drop_repeats against a plain loop: a sample is stale when it equals its stream's previous
    one in every column (per key, when given)."""
    from uwb_ibe.recording import drop_repeats

    rng = np.random.default_rng(4)
    values = rng.integers(0, 3, (400, 2)).astype(float)       # many exact repeats
    key = rng.integers(0, 4, 400)
    last, expected = {}, []
    for v, k in zip(values, key):
        expected.append(k not in last or bool(np.any(v != last[k])))
        last[k] = v
    np.testing.assert_array_equal(drop_repeats(values, key=key), expected)
    plain = [True] + [bool(np.any(values[i] != values[i - 1])) for i in range(1, 400)]
    np.testing.assert_array_equal(drop_repeats(values), plain)


def _real_sensor_csv(d: Path, out: Path, rng, height: str) -> np.ndarray:
    """The flight's CSV as a real Crazyflie logs it: the IMU at a 50 Hz log rate, each sensor's
    values repeated where the log ran faster than the sensor (a ToF height at 25 Hz logged at
    50 Hz), no barometer, ground truth with positions only, a byte-order mark on one file.
    ``height``: "flowdeck" (flowdeck.csv), "height" (height.csv) or "none". Returns the height
    samples written (time, value) without their repeats."""
    out.mkdir(parents=True, exist_ok=True)
    for name in ("uwb.csv", "anchors.csv"):
        (out / name).write_text((d / "csv" / name).read_text())
    imu = np.loadtxt(d / "csv" / "imu.csv", delimiter=",", skiprows=1)
    np.savetxt(out / "imu.csv", imu[::20], delimiter=",", header=HEADERS["imu.csv"], comments="", fmt="%.17g")
    (out / "imu.csv").write_text("\ufeff" + (out / "imu.csv").read_text())
    truth = np.loadtxt(d / "csv" / "groundtruth.csv", delimiter=",", skiprows=1)
    np.savetxt(out / "groundtruth.csv", truth[:, :4], delimiter=",", header="time_s,x_m,y_m,z_m", comments="",
               fmt="%.17g")
    t = np.arange(truth[0, 0], truth[-1, 0], 0.04)
    z = np.round(np.interp(t, truth[:, 0], truth[:, 3]) + 0.01 * rng.standard_normal(t.size), 3)
    logged_t = np.arange(truth[0, 0], truth[-1, 0], 0.02)
    logged = z[np.minimum(np.searchsorted(t, logged_t, side="right") - 1, t.size - 1)]
    if height == "flowdeck":
        np.savetxt(out / "flowdeck.csv", np.column_stack([logged_t, 0 * logged_t, 0 * logged_t, logged]), delimiter=",",
                   header="time_s,flow_x,flow_y,zrange_m", comments="", fmt="%.17g")
    elif height == "height":
        np.savetxt(out / "height.csv", np.column_stack([logged_t, logged]), delimiter=",", header="time_s,height_m",
                   comments="", fmt="%.17g")
    keep = np.concatenate([[True], logged[1:] != logged[:-1]])
    return np.column_stack([logged_t[keep], logged[keep]])


def _position_error(directory) -> float:
    """The base replay's median over the laps of their median position error, m."""
    run = replay_flight(directory, "base")
    assert len(run["iterations"]) >= 5
    return float(np.median([r["median_p"] for r in run["iterations"]]))


@pytest.mark.slow
def test_a_flight_with_real_sensors_imports_and_replays(csv_flight, tmp_path):
    """A flight as real Crazyflie logs are (``_real_sensor_csv``): the flow deck's absolute height
    is the height channel with offset 0 (the lap logs' baro_offset, the hello's
    baro_offset_prior_std), its stale repeats dropped; a flight without any height sensor imports
    too (ranges alone). Positions-only ground truth: the replay's position errors, no `truth`
    framework (it flies on the true attitude), no --tag-offset."""
    from uwb_ibe.importing import ABSOLUTE_HEIGHT_OFFSET_STD

    sc, d = csv_flight
    start = ",".join(str(x) for x in sc.waypoints[0] + sc.vehicle.start_offset)
    errors = {}
    for height in ("flowdeck", "height", "none"):
        src = tmp_path / f"csv-{height}"
        written = _real_sensor_csv(d, src, np.random.default_rng(1), height)
        res = CliRunner().invoke(main, ["import", "csv", str(src), "--out", str(tmp_path / height), "--gate", start,
                                        "--tuning", str(PROFILE), "--set", "baro_std=0.02", "--set", "gyro_bias_std=0"])
        assert res.exit_code == 0, res.output
        hello, laps = read_recorded_flight(tmp_path / height)
        # the profile's noise model and hardware description go into the hello, --set over the file
        assert (hello["tuning"]["accel_std"], hello["tuning"]["baro_std"]) == (0.5, 0.02)
        assert hello["tuning"]["offset_deviation_std"] == 0.03 and hello["tuning"]["gyro_bias_std"] == 0
        if height == "none":
            assert all(lap["baro_time"].size == 0 for lap in laps) and "baro_offset_prior_std" not in hello["tuning"]
        else:
            assert hello["tuning"]["baro_offset_prior_std"] == ABSOLUTE_HEIGHT_OFFSET_STD
            assert all(lap["baro_offset"] == 0.0 for lap in laps)
            got = np.concatenate([lap["baro_time"] for lap in laps])
            k = np.searchsorted(written[:, 0], got)
            np.testing.assert_allclose(written[k, 0], got, atol=1e-9)     # every one written, none repeated
            np.testing.assert_array_equal(np.concatenate([lap["baro_altitude"] for lap in laps]), written[k, 1])
        errors[height] = _position_error(tmp_path / height)
    assert errors["flowdeck"] == errors["height"]
    assert errors["flowdeck"] < 0.5 * errors["none"]   # measured 0.13 m against 0.41 m with ranges alone
    with pytest.raises(ValueError, match="positions only"):
        replay_flight(tmp_path / "flowdeck", "truth")
    res = CliRunner().invoke(main, ["import", "csv", str(tmp_path / "csv-flowdeck"), "--out", str(tmp_path / "in-logs"),
                                    "--gate", start, "--truth-in-logs"])
    assert res.exit_code == 0, res.output
    with pytest.raises(ValueError, match="positions only"):     # with the truth in the laps too
        replay_flight(tmp_path / "in-logs", "truth")
    res = CliRunner().invoke(main, ["import", "csv", str(tmp_path / "csv-flowdeck"), "--out", str(tmp_path / "o"),
                                    "--gate", start, "--tag-offset", "0.01,0,0"])
    assert res.exit_code != 0 and "positions only" in res.output
    for bad, needle in (("huber_scale=2", "unknown key 'huber_scale'"), ("offset_deviation_std=-1", "offset_deviation_std")):
        res = CliRunner().invoke(main, ["import", "csv", str(tmp_path / "csv-flowdeck"), "--out", str(tmp_path / "o"),
                                        "--gate", start, "--set", bad])
        assert res.exit_code != 0 and needle in res.output and not (tmp_path / "o").exists(), res.output


def test_a_zero_quaternion_in_the_ground_truth_is_named(csv_flight, tmp_path):
    sc, d = csv_flight
    bad = tmp_path / "csv"
    bad.mkdir()
    for f in (d / "csv").iterdir():
        (bad / f.name).write_text(f.read_text())
    lines = (bad / "groundtruth.csv").read_text().split("\n")
    cols = lines[5].split(",")
    lines[5] = ",".join(cols[:4] + ["0", "0", "0", "0"])
    (bad / "groundtruth.csv").write_text("\n".join(lines))
    res = CliRunner().invoke(main, ["import", "csv", str(bad), "--out", str(tmp_path / "o"), "--gate", "3,0,1.5"])
    assert res.exit_code != 0 and "line 6: the quaternion qw,qx,qy,qz is not a rotation" in res.output, res.output


def test_a_crazyflie_log_with_a_fixed_rate_imu_and_the_flow_deck():
    """A log whose IMU is a fixed-rate log block (acc.x/y/z in g, gyro.x/y/z in deg/s) and whose
    height is the flow deck's range.zrange (mm), without estBarometer: the Recording holds the
    IMU in SI units, the height in m as an absolute height, each without its stale repeats."""
    from uwb_ibe.crazyflie import encode_usdlog, recording_from_events, decode_usdlog
    from uwb_ibe.recording import without_repeats

    types = {"fixedFrequency": (1, [("acc.x", "f"), ("acc.y", "f"), ("acc.z", "f"), ("gyro.x", "f"), ("gyro.y", "f"),
                                    ("gyro.z", "f"), ("range.zrange", "H")]),
             "estDistance": (4, [("distance.id", "B"), ("distance.distance", "f")])}
    rng = np.random.default_rng(2)
    records, zr = [], []
    for k in range(40):
        acc = (0.01 * k, -0.02, 1.0) if k != 7 else (0.01 * 6, -0.02, 1.0)   # sample 7 repeats sample 6's IMU
        if k == 7:
            acc, gyr = records[-2][2][:3], records[-2][2][3:6]
        else:
            gyr = tuple(rng.normal(0, 5, 3))
        z = 500 + 10 * (k // 2)                                               # the ToF at half the log rate
        zr.append(z)
        records.append(("fixedFrequency", 0.02 * k, (*acc, *gyr, z)))
        records.append(("estDistance", 0.02 * k + 0.01, (k % 4, 2.0 + 0.001 * k)))
    records.sort(key=lambda r: r[1])
    ev = decode_usdlog(encode_usdlog(types, records))
    rec = without_repeats(recording_from_events(ev, np.eye(4, 3), np.arange(4), "log"))
    assert rec.height_absolute
    np.testing.assert_allclose(rec.baro_altitude, np.unique(zr) / 1000.0)
    assert rec.imu_time.size == 39 and 0.14 not in np.round(rec.imu_time, 6)
    block = [r[2] for r in records if r[0] == "fixedFrequency"]
    np.testing.assert_allclose(rec.accel[0], np.float32(block[0][:3]) * 9.81, rtol=1e-6)
    np.testing.assert_allclose(rec.gyro[1], np.deg2rad(np.float32(block[1][3:6])), rtol=1e-6)
    assert rec.range.size == 40


# ------------------------------------------------------------------------------ TDOA range differences
#: an 8-anchor arena (m), and the ids its anchors file gives them, not in index order
TDOA_ANCHORS = np.array([[-3.1, -4.0, 0.2], [-3.2, 3.8, 3.0], [3.7, 3.7, 0.2], [4.0, -4.4, 3.2],
                         [-3.1, -4.4, 3.0], [3.9, -3.9, 0.2], [4.1, 3.8, 3.2], [-3.1, 3.4, 0.2]])
TDOA_IDS = np.array([27, 20, 25, 21, 26, 22, 24, 23])


def _tdoa_rows(n: int = 240, seed: int = 0):
    """n exact TDOA rows on a circle (r 1.5 m, z 1.5 m): time (n,) s, A (n,), B (n,) indices
    (B ≠ A), difference ‖p − p_B‖ − ‖p − p_A‖ (n,) m, position (n, 3) m."""
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0.0, 2.0, n))
    p = np.stack([1.5 * np.cos(0.6 * t), 1.5 * np.sin(0.6 * t), np.full(n, 1.5)], axis=1)
    a = rng.integers(0, 8, n)
    b = (a + rng.integers(1, 8, n)) % 8
    diff = np.linalg.norm(p - TDOA_ANCHORS[b], axis=1) - np.linalg.norm(p - TDOA_ANCHORS[a], axis=1)
    return t, a, b, diff, p


def _write_tdoa_csv_flight(d: Path, rows=None) -> tuple:
    """A small CSV flight with tdoa.csv (and imu.csv, groundtruth.csv, anchors.csv) in ``d``;
    returns _tdoa_rows's arrays."""
    t, a, b, diff, p = rows or _tdoa_rows()
    d.mkdir(parents=True, exist_ok=True)
    ti = np.arange(0.0, 2.0, 0.005)
    imu = np.column_stack([ti, np.zeros(ti.size), np.zeros(ti.size), np.full(ti.size, 9.81), np.zeros((ti.size, 3))])
    imu[:, 1] = 1e-3 * np.arange(ti.size)          # no two IMU samples alike (none a stale repeat)
    tables = {"imu.csv": imu, "tdoa.csv": np.column_stack([t, TDOA_IDS[a], TDOA_IDS[b], diff]),
              "groundtruth.csv": np.column_stack([t, p, np.tile([1.0, 0, 0, 0], (t.size, 1))]),
              "anchors.csv": np.column_stack([TDOA_IDS, TDOA_ANCHORS])}
    for name, data in tables.items():
        np.savetxt(d / name, data, delimiter=",", header=HEADERS[name], comments="", fmt="%.17g")
    return t, a, b, diff, p


def test_tdoa_multilateration_recovers_a_point_from_exact_differences():
    """Differences of consecutive pairs (as TDoA2 gives) and of random pairs (TDoA3), from the
    default start and from one 3 m off: the true point."""
    from uwb_ibe.importing import robust_multilaterate

    p = np.array([1.2, -0.7, 1.4])
    for a, b in ((np.arange(8), (np.arange(8) + 1) % 8), _tdoa_rows(60, seed=3)[1:3]):
        z = np.linalg.norm(p - TDOA_ANCHORS[b], axis=1) - np.linalg.norm(p - TDOA_ANCHORS[a], axis=1)
        for start in (None, p + [3.0, 0.0, 0.0]):
            np.testing.assert_allclose(multilaterate(TDOA_ANCHORS, b, z, start, reference=a), p, atol=1e-8)
            np.testing.assert_allclose(robust_multilaterate(TDOA_ANCHORS, b, z, start, reference=a), p, atol=1e-8)


def test_robust_tdoa_multilateration_drops_gross_outliers():
    """A tenth of the rows metres off and one longer than its anchors' baseline (impossible):
    robust_multilaterate still finds the true point from the rest; the plain fix does not."""
    from uwb_ibe.importing import robust_multilaterate
    from uwb_ibe.protocol.ranging import within_baseline

    t, a, b, z, _ = _tdoa_rows(200, seed=5)
    p = np.array([0.4, 1.1, 1.5])
    z = np.linalg.norm(p - TDOA_ANCHORS[b], axis=1) - np.linalg.norm(p - TDOA_ANCHORS[a], axis=1)
    bad = z.copy()
    bad[::10] += 3.0
    bad[7] = 150.0
    assert not within_baseline(TDOA_ANCHORS, b, a, bad)[7] and within_baseline(TDOA_ANCHORS, b, a, z).all()
    np.testing.assert_allclose(robust_multilaterate(TDOA_ANCHORS, b, bad, reference=a), p, atol=1e-6)
    assert np.linalg.norm(multilaterate(TDOA_ANCHORS, b, bad, reference=a) - p) > 0.1


def test_tdoa_los_labels_and_counts_are_per_pair_and_per_anchor():
    """los_labels of differences: one constant offset per pair (B, A) (the median of its true
    errors), a row line of sight within √2 LOS_LABEL_TOLERANCE of it (a difference's noise is two
    anchors'); ranges_per_anchor counts a difference for both its anchors."""
    from uwb_ibe.importing import LOS_LABEL_TOLERANCE, los_labels, ranges_per_anchor

    p = np.tile([1.0, 0.5, 1.5], (8, 1))
    b = np.array([1, 1, 1, 1, 2, 2, 2, 1])
    a = np.array([0, 0, 0, 0, 0, 0, 0, 2])
    err = np.array([0.2, 0.21, 0.19, 0.2 + 1.7 * LOS_LABEL_TOLERANCE, -0.1, -0.1, -0.1 - 1.3 * LOS_LABEL_TOLERANCE, 0.5])
    z = np.linalg.norm(p - TDOA_ANCHORS[b], axis=1) - np.linalg.norm(p - TDOA_ANCHORS[a], axis=1) + err
    labels, c = los_labels(TDOA_ANCHORS, b, z, p, a)
    assert c.shape == (8, 8)
    np.testing.assert_allclose([c[1, 0], c[2, 0], c[1, 2]], [0.205, -0.1, 0.5], atol=1e-12)
    assert np.isnan(c[0, 1])
    np.testing.assert_array_equal(labels, [True, True, True, False, True, True, True, True])
    np.testing.assert_array_equal(ranges_per_anchor(b, a, 8), [7, 5, 4, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(ranges_per_anchor(b, np.full(8, -1), 8), [0, 5, 3, 0, 0, 0, 0, 0])


def test_a_tdoa_csv_flight_reads_as_differences(tmp_path):
    """tdoa.csv (time_s, anchor_a, anchor_b, diff_m; ids in the anchors file's order, not 0…):
    range_anchor the index of anchor_b, range_reference that of anchor_a, the differences as
    written — the model at the true point; the laps cut from it carry range_reference (int32)."""
    from uwb_ibe.importing import _flight_log
    from uwb_ibe.protocol.ranging import model_distance
    from uwb_ibe.recording import read_csv_flight

    t, a, b, diff, p = _write_tdoa_csv_flight(tmp_path / "csv")
    rec = read_csv_flight(tmp_path / "csv")
    assert rec.tdoa
    np.testing.assert_array_equal(rec.range_anchor, b)
    np.testing.assert_array_equal(rec.range_reference, a)
    np.testing.assert_allclose(rec.range, diff, atol=1e-12)
    np.testing.assert_allclose(model_distance(rec.anchors, rec.range_anchor, rec.range_reference, p), rec.range, atol=1e-12)
    lap = _flight_log(rec, 0.5, 1.5)
    m = (t > 0.5) & (t <= 1.5)
    assert lap["range_reference"].dtype == np.int32
    np.testing.assert_array_equal(lap["range_reference"], a[m])
    np.testing.assert_array_equal(lap["range_anchor"], b[m])
    assert "range_reference" not in _flight_log(_twr_copy(tmp_path), 0.5, 1.5)


def _twr_copy(tmp_path):
    """A TWR copy of the small TDOA flight (uwb.csv of the distances to B)."""
    from uwb_ibe.recording import read_csv_flight

    t, a, b, diff, p = _tdoa_rows()
    d = tmp_path / "twr"
    _write_tdoa_csv_flight(d)
    (d / "tdoa.csv").unlink()
    np.savetxt(d / "uwb.csv", np.column_stack([t, TDOA_IDS[b], np.linalg.norm(p - TDOA_ANCHORS[b], axis=1)]),
               delimiter=",", header=HEADERS["uwb.csv"], comments="", fmt="%.17g")
    return read_csv_flight(d)


TDOA_BAD = [
    ("tdoa.csv", _first_row(3, "nan"), "line 2 holds a non-finite value"),
    ("tdoa.csv", _first_row(3, "1e4"), "line 2: diff_m 10000 is outside [-1000, 1000] m"),
    ("tdoa.csv", _first_row(1, "20.5"), "anchor_a 20.5 is not a whole number"),
    ("tdoa.csv", _first_row(2, "99"), "anchor id 99 is not in"),
    ("tdoa.csv", _first_row(1, "99"), "anchor id 99 is not in"),
    ("tdoa.csv", lambda t: t.replace("anchor_b", "anchor"), "header must be time_s,anchor_a,anchor_b,diff_m"),
    ("tdoa.csv", lambda t: t.split("\n", 1)[0] + "\n", "tdoa.csv: no ranges"),
    ("uwb.csv", lambda t: "time_s,anchor_id,range_m\n0.1,20,2.5\n", "has both uwb.csv and tdoa.csv"),
    ("tdoa.csv", None, "missing uwb.csv or tdoa.csv"),
]


@pytest.mark.parametrize("name, change, needle", TDOA_BAD)
def test_bad_tdoa_csv_files_get_one_line_and_nothing_is_written(tmp_path, name, change, needle):
    """A non-finite or out-of-bounds difference, an id that is not whole or not in the anchors
    file, a wrong header, no rows, both uwb.csv and tdoa.csv, or neither: one line naming the
    file, nothing written."""
    d = tmp_path / "csv"
    _write_tdoa_csv_flight(d)
    if change is None:
        (d / name).unlink()
    else:
        (d / name).write_text(change((d / name).read_text() if (d / name).exists() else ""))
    res = CliRunner().invoke(main, ["import", "csv", str(d), "--out", str(tmp_path / "o"), "--gate", "1.5,0,1.5"])
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code != 0 and len(lines) == 1 and needle in lines[0] and str(d) in lines[0], res.output
    assert not (tmp_path / "o").exists()


def test_a_tdoa_csv_row_of_an_anchor_with_itself_is_refused(tmp_path):
    d = tmp_path / "csv"
    _write_tdoa_csv_flight(d)
    text = (d / "tdoa.csv").read_text().split("\n")
    cells = text[3].split(",")
    cells[2] = cells[1]
    text[3] = ",".join(cells)
    (d / "tdoa.csv").write_text("\n".join(text))
    res = CliRunner().invoke(main, ["import", "csv", str(d), "--out", str(tmp_path / "o"), "--gate", "1.5,0,1.5"])
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code != 0 and len(lines) == 1 and "line 4: anchor_a equals anchor_b" in lines[0], res.output


def _tdoa_events(rows=None):
    """Records of a short TDOA log: IMU, estTDOA (ids of TDOA_IDS), estPose at the rows' times."""
    t, a, b, diff, p = rows or _tdoa_rows(40)
    records = [("estAcceleration", 0.001 * k, (0.001 * k, 0.0, 1.0)) for k in range(2000)]
    records += [("estGyroscope", 0.001 * k, (0.0, 0.0, 0.0)) for k in range(2000)]
    records += [("estTDOA", tk, (int(TDOA_IDS[ak]), int(TDOA_IDS[bk]), dk)) for tk, ak, bk, dk in zip(t, a, b, diff)]
    records += [("estPose", tk, (*pk, 0.0, 0.0, 0.0, 1.0)) for tk, pk in zip(t, p)]
    return sorted(records, key=lambda r: r[1])


def test_crazyflie_estTDOA_events_decode_to_differences(tmp_path):
    """estTDOA (idA, idB, distanceDiff) through encode_usdlog and the reader: range_anchor the
    index of idB, range_reference that of idA, range the difference (float32 on the card); no
    barometer needed."""
    from uwb_ibe.crazyflie import read_crazyflie_logs

    rows = _tdoa_rows(40)
    (tmp_path / "log").write_bytes(encode_usdlog_for_tests(_tdoa_events(rows)))
    np.savetxt(tmp_path / "anchors.csv", np.column_stack([TDOA_IDS, TDOA_ANCHORS]), delimiter=",",
               header=HEADERS["anchors.csv"], comments="", fmt="%.17g")
    rec = read_crazyflie_logs([tmp_path / "log"], tmp_path / "anchors.csv")
    t, a, b, diff, _ = rows
    assert rec.tdoa and rec.baro_time.size == 0
    np.testing.assert_array_equal(rec.range_anchor, b)
    np.testing.assert_array_equal(rec.range_reference, a)
    np.testing.assert_array_equal(rec.range, np.float32(diff))
    np.testing.assert_allclose(rec.range_time, t, atol=1e-6)


def encode_usdlog_for_tests(records) -> bytes:
    from uwb_ibe.crazyflie import encode_usdlog

    return encode_usdlog(CF_TYPES, records)


@pytest.mark.parametrize("change, needle", [
    (lambda r: ("estTDOA", r[1], (r[2][0], r[2][1], float("nan"))), "estTDOA sample 0"),
    (lambda r: ("estTDOA", r[1], (r[2][0], r[2][1], 1e4)), "estTDOA sample 0"),
    (lambda r: ("estTDOA", r[1], (r[2][0], r[2][0], 1.0)), "idA equals idB"),
    (lambda r: ("estTDOA", r[1], (99, r[2][1], 1.0)), "anchor id 99 is not in"),
    (lambda r: ("estDistance", r[1], (int(TDOA_IDS[0]), 2.0)), "both estDistance and estTDOA"),
])
def test_bad_crazyflie_tdoa_logs_get_one_line(tmp_path, change, needle):
    """A NaN or out-of-bounds difference, a pair of an anchor with itself, an unknown id, a log
    with both two-way ranges and differences: one line naming the file, nothing written."""
    records = _tdoa_events()
    k = next(i for i, r in enumerate(records) if r[0] == "estTDOA")
    if needle.startswith("both"):
        records.insert(k, change(records[k]))
    else:
        records[k] = change(records[k])
    (tmp_path / "log").write_bytes(encode_usdlog_for_tests(records))
    np.savetxt(tmp_path / "anchors.csv", np.column_stack([TDOA_IDS, TDOA_ANCHORS]), delimiter=",",
               header=HEADERS["anchors.csv"], comments="", fmt="%.17g")
    res = CliRunner().invoke(main, ["import", "crazyflie", str(tmp_path / "log"), "--anchors", str(tmp_path / "anchors.csv"),
                                    "--out", str(tmp_path / "o"), "--gate", "1.5,0,1.5"])
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code != 0 and len(lines) == 1 and needle in lines[0] and str(tmp_path / "log") in lines[0], res.output
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------------------ the UTIL TDOA flights
UTIL_FLIGHTS = ("0426-traj1", "0426-traj5", "0426-traj7", "0426-traj13")


def _util_tdoa() -> Path:
    """The UTIL dataset's TDOA flights (utiasDSL/util-uwb-dataset, 2_data/sd-card-data/0426/; W. Zhao,
    A. Goudar, X. Qiao, A. P. Schoellig, IJRR 43(10), 2024) under $UWB_IBE_REALDATA/util-tdoa."""
    import os

    root = os.environ.get("UWB_IBE_REALDATA")
    if not root:
        pytest.skip("UWB_IBE_REALDATA is not set (the folder of real flights)")
    d = Path(root) / "util-tdoa"
    if not d.is_dir():
        pytest.skip(f"{d}: not a folder (UWB_IBE_REALDATA must hold util-tdoa/)")
    return d


@pytest.mark.parametrize("flight", UTIL_FLIGHTS)
def test_the_util_tdoa_flights_decode_to_differences_that_match_their_truth(flight):
    """Each UTIL flight's event log read as a TDOA Recording: every row a difference; against the
    motion-capture truth (model_distance at the true position, while airborne), every pair seen
    50 times or more has its median error within ±0.3 m — a swapped idA/idB or a wrong anchor
    mapping would be metres off — and the median absolute error is below 0.3 m. traj13's metal
    obstacle biases one anchor's pairs further: 0.5 m there."""
    from uwb_ibe.crazyflie import read_crazyflie_logs
    from uwb_ibe.protocol.ranging import model_distance

    d = _util_tdoa()
    rec = read_crazyflie_logs([d / flight], d / "anchors.csv")
    assert rec.tdoa and np.all(rec.range_reference >= 0) and np.all(rec.range_reference != rec.range_anchor)
    assert (rec.baro_time.size > 0) == (flight == "0426-traj1")
    tt, pt, _ = rec.truth
    p = np.stack([np.interp(rec.range_time, tt, pt[:, k]) for k in range(3)], axis=1)
    air = p[:, 2] > 0.3
    e = (rec.range - model_distance(rec.anchors, rec.range_anchor, rec.range_reference, p))[air]
    pair = (rec.range_anchor * rec.anchors.shape[0] + rec.range_reference)[air]
    medians = [np.median(e[pair == g]) for g in np.unique(pair) if np.sum(pair == g) >= 50]
    bound = 0.5 if flight == "0426-traj13" else 0.3
    assert len(medians) >= 8 and np.max(np.abs(medians)) <= bound, medians
    assert np.median(np.abs(e)) < 0.3


def _tdoa_lap_logs(tmp_path) -> Path:
    """A TDOA recording in the lap-log format (hello ranging tdoa, two laps with range_reference
    and the truth), made from the small TDOA CSV flight without the onboard estimate (est_* zero):
    what the exporters read."""
    from uwb_ibe.importing import _flight_log
    from uwb_ibe.protocol.logfiles import LapLogWriter
    from uwb_ibe.recording import read_csv_flight

    _write_tdoa_csv_flight(tmp_path / "src")
    rec = read_csv_flight(tmp_path / "src")
    writer = LapLogWriter(tmp_path / "logs")
    wp = np.stack([1.5 * np.cos(np.linspace(0, 6, 16)), 1.5 * np.sin(np.linspace(0, 6, 16)), np.full(16, 1.5)], axis=1)
    writer.hello({"framework": "base", "anchors": rec.anchors, "waypoints": wp, "parametrization": "piecewise_linear",
                  "n_basis": 50, "ranging": "tdoa"})
    tt, tp, tq = rec.truth
    for j, (t0, t1) in enumerate(((0.0, 1.0), (1.0, 1.995)), 1):
        lap = _flight_log(rec, t0, t1)
        t = lap["est_time"]
        lap.update(true_position=np.stack([np.interp(t, tt, tp[:, k]) for k in range(3)], axis=1),
                   true_velocity=np.zeros((t.size, 3)), true_quaternion=np.tile([1.0, 0, 0, 0], (t.size, 1)))
        writer.lap({"iteration": j, "baro_offset": 0.0, **lap})
    return tmp_path / "logs"


def test_the_exporters_write_a_tdoa_recording_as_tdoa_csv_and_estTDOA(tmp_path):
    """The tests' own writers of a TDOA recording: export_csv writes tdoa.csv (no uwb.csv) and
    export_crazyflie estTDOA events; each read back holds the recording's rows (B, A, difference)."""
    from uwb_ibe.crazyflie import read_crazyflie_logs
    from uwb_ibe.recording import read_csv_flight

    logs = _tdoa_lap_logs(tmp_path)
    _, laps = read_recorded_flight(logs)
    want = [np.concatenate([g[k] for g in laps]) for k in ("range_anchor", "range_reference", "range")]
    export_csv(logs, tmp_path / "csv")
    assert (tmp_path / "csv" / "tdoa.csv").exists() and not (tmp_path / "csv" / "uwb.csv").exists()
    rec = read_csv_flight(tmp_path / "csv")
    paths = export_crazyflie(logs, tmp_path / "cf")
    cf = read_crazyflie_logs(paths, tmp_path / "cf" / "anchors.csv")
    for got, exact in ((rec, True), (cf, False)):     # the card holds float32
        np.testing.assert_array_equal(got.range_anchor, want[0])
        np.testing.assert_array_equal(got.range_reference, want[1])
        np.testing.assert_allclose(got.range, want[2], rtol=0 if exact else 1e-6, atol=0 if exact else 1e-6)


def test_the_truth_velocity_of_a_bursty_stream_is_the_motion_not_its_noise():
    """A circle (0.9 m/s) sampled in bursts (steps of 25 µs to 14 ms) with mm-quantised positions,
    as a motion-capture pose logged on arrival: truth_velocity is the circle's velocity within
    0.05 m/s; neighbouring differences would be metres per second off."""
    from uwb_ibe.importing import truth_velocity

    rng = np.random.default_rng(0)
    t = np.cumsum(rng.choice([2.5e-5, 5e-4, 3.3e-3, 1.4e-2], 4000))
    w, r = 0.6, 1.5
    p = np.round(np.stack([r * np.cos(w * t), r * np.sin(w * t), np.full(t.size, 1.5)], axis=1), 3)
    v = np.stack([-r * w * np.sin(w * t), r * w * np.cos(w * t), np.zeros(t.size)], axis=1)
    inner = (t > t[0] + 0.05) & (t < t[-1] - 0.05)
    assert np.max(np.linalg.norm(truth_velocity(t, p) - v, axis=1)[inner]) < 0.05
    assert np.percentile(np.linalg.norm(np.gradient(p, t, axis=0) - v, axis=1), 95) > 1.0


@pytest.mark.parametrize("flight", UTIL_FLIGHTS)
def test_the_util_tdoa_flights_import_end_to_end(flight, tmp_path):
    """`uwb-ibe import crazyflie` of each UTIL flight without a start position or a barometer
    (three of the four have none): cut where the vehicle passes the far side of its circles
    (the side it reaches only circling; at the start point it hovers before and after), every
    lap one circle — its duration the commanded 2π/0.6 s —, the hello ranging tdoa, the laps'
    range_reference int32 B ≠ A, with line-of-sight labels; the re-run onboard estimate follows
    the truth (median error below 0.6 m)."""
    d = _util_tdoa()
    out = tmp_path / "imp"
    res = CliRunner().invoke(main, ["import", "crazyflie", str(d / flight), "--anchors", str(d / "anchors.csv"),
                                    "--out", str(out), "--gate=-1.5,0,1.5", "--gate-radius", "0.7",
                                    "--airborne-above", "0.3", "--truth-in-logs"])
    assert res.exit_code == 0, res.output
    hello, laps = read_recorded_flight(out)
    assert hello["ranging"] == "tdoa" and len(laps) == 3
    for lap in laps:
        assert lap["est_time"][-1] - lap["est_time"][0] == pytest.approx(2 * math.pi / 0.6, abs=0.5)
        assert lap["range_reference"].dtype == np.int32 and lap["range_reference"].size == lap["range"].size
        assert np.all(lap["range_reference"] != lap["range_anchor"]) and np.all(lap["range_reference"] >= 0)
        assert 0.2 < lap["range_los"].mean() < 1.0
    with np.load(out / "groundtruth.npz") as gt:
        est = np.concatenate([lap["est_position"] for lap in laps])
        assert np.median(np.linalg.norm(est - gt["position"], axis=1)) < 0.6


# ------------------------------------------------------------------------------ a simulated TDOA flight
@pytest.fixture(scope="module")
def tdoa_flight(tmp_path_factory):
    """A 6-lap base flight on A-tdoa (TDoA2 differences, seed 2), its logs and the replays of
    its own logs (per-lap MAE p, base and ribe); skipped where the simulator has no TDOA set-up."""
    from uwb_ibe.sim.scenario import shipped_scenarios

    if "A-tdoa" not in shipped_scenarios():
        pytest.skip("the simulator has no TDOA set-up A-tdoa")
    d = tmp_path_factory.mktemp("tdoa-flight")
    sc = load_scenario("A-tdoa")
    fly(sc, "base", 6, 2, save_logs=d / "logs")
    own = {fw: [r["mae_p"] for r in replay_flight(d / "logs", fw)["iterations"]] for fw in ("base", "ribe")}
    return sc, d, own


@pytest.mark.slow
def test_a_simulated_tdoa_flight_imports_and_replays_like_its_own_logs(tdoa_flight, tmp_path):
    """A simulated TDOA flight written by the tests' own writers as tdoa.csv and as estTDOA event
    logs, imported (its waypoints, start, noise model; cut at its own lap times) and replayed with
    base and ribe: hello ranging tdoa, and every lap's MAE p within 10 % of the replays of the
    flight's own --save-logs (``_assert_replays_like_own``)."""
    sc, d, own = tdoa_flight
    export_csv(d / "logs", tmp_path / "csv")
    assert (tmp_path / "csv" / "tdoa.csv").exists()
    paths = export_crazyflie(d / "logs", tmp_path / "cf")
    np.savetxt(tmp_path / "wp.csv", sc.waypoints, delimiter=",")
    start = ",".join(str(x) for x in sc.waypoints[0] + sc.vehicle.start_offset)
    routes = {"csv": ["csv", str(tmp_path / "csv")],
              "cf": ["crazyflie", *map(str, paths), "--anchors", str(tmp_path / "cf" / "anchors.csv")]}
    for route, args in routes.items():
        res = CliRunner().invoke(main, ["import", *args, "--out", str(tmp_path / f"imp-{route}"), "--lap-times",
                                        _own_lap_times(d), "--start-position", start,
                                        "--waypoints", str(tmp_path / "wp.csv"), *_noise_settings(sc)])
        assert res.exit_code == 0, res.output
        hello, laps = read_recorded_flight(tmp_path / f"imp-{route}")
        assert hello["ranging"] == "tdoa" and all(np.all(lap["range_reference"] >= 0) for lap in laps)
        _assert_replays_like_own(tmp_path / f"imp-{route}", own, "lap-times")


def test_running_median_is_the_median_of_each_centred_window():
    from uwb_ibe.importing import running_median

    x = np.random.default_rng(3).normal(size=(40, 3))
    padded = np.concatenate([np.repeat(x[:1], 5, axis=0), x, np.repeat(x[-1:], 5, axis=0)])
    want = np.array([np.median(padded[k:k + 11], axis=0) for k in range(40)])
    np.testing.assert_array_equal(running_median(x, 11), want)


@pytest.mark.slow
@pytest.mark.parametrize("flight", UTIL_FLIGHTS)
def test_the_util_tdoa_flights_import_without_their_truth(flight, tmp_path):
    """Each UTIL flight, its airborne part without the ground truth (and without a start
    position): the laps are cut on the multilateration track of the differences, at the far-side
    gate — the same three laps as the truth's passes, each boundary within 0.3 s — and the
    start is the robust fix of the first differences, within 0.5 m of the truth."""
    import dataclasses

    from uwb_ibe.crazyflie import read_crazyflie_logs
    from uwb_ibe.importing import gate_passes, import_recording

    d = _util_tdoa()
    rec = read_crazyflie_logs([d / flight], d / "anchors.csv")
    tt, pt, _ = rec.truth
    up = tt[pt[:, 2] > 0.3]

    def air(t):
        return (t >= up[0]) & (t <= up[-1])

    r, i, z = air(rec.range_time), air(rec.imu_time), air(rec.baro_time)
    blind = dataclasses.replace(rec, truth=None, range_time=rec.range_time[r], range_anchor=rec.range_anchor[r],
                                range=rec.range[r], range_reference=rec.range_reference[r], imu_time=rec.imu_time[i],
                                accel=rec.accel[i], gyro=rec.gyro[i], baro_time=rec.baro_time[z],
                                baro_altitude=rec.baro_altitude[z])
    got = import_recording(blind, tmp_path / "imp", gate=[-1.5, 0.0, 1.5], gate_radius=0.7)
    truth_bounds = gate_passes(tt[air(tt)], pt[air(tt)], [-1.5, 0.0, 1.5], 0.7)
    assert got["laps"] == 3 and truth_bounds.size == 4
    np.testing.assert_allclose(got["boundaries"], truth_bounds, atol=0.3)
    t0 = got["boundaries"][0] - 1.0
    truth0 = np.array([np.interp(t0, tt, pt[:, k]) for k in range(3)])
    assert np.linalg.norm(got["initial_position"] - truth0) < 0.5


def test_a_difference_longer_than_its_baseline_is_dropped_on_reading(tmp_path):
    """A tdoa.csv row whose |diff_m| exceeds its two anchors' distance by more than the noise
    margin (no position explains it) is dropped with the stale samples; the rows a position can
    explain, and one just within the margin, are all kept."""
    from uwb_ibe.protocol.ranging import BASELINE_MARGIN_M, within_baseline
    from uwb_ibe.recording import read_csv_flight

    t, a, b, diff, p = _tdoa_rows()
    baseline = np.linalg.norm(TDOA_ANCHORS[a] - TDOA_ANCHORS[b], axis=1)
    bad = diff.copy()
    bad[[3, 50]] = np.array([1.0, -1.0]) * (baseline[[3, 50]] + BASELINE_MARGIN_M + 0.01)
    bad[7] = baseline[7] + 0.9 * BASELINE_MARGIN_M
    _write_tdoa_csv_flight(tmp_path / "csv", (t, a, b, bad, p))
    rec = read_csv_flight(tmp_path / "csv")
    keep = np.ones(t.size, dtype=bool)
    keep[[3, 50]] = False
    np.testing.assert_array_equal(rec.range_time, t[keep])
    np.testing.assert_array_equal(within_baseline(TDOA_ANCHORS, b, a, bad), keep)


# ------------------------------------------------------------------------------ the accelerometer's scale
def _imu_segments(rng, segments):
    """IMU samples at 500 Hz of consecutive segments (seconds, z reading m/s², tilt rad about x,
    accelerometer noise m/s², gyro noise rad/s) → (time, accel, gyro, still: the segment is a rest)."""
    t, f, w, still, t0 = [], [], [], [], 0.0
    for seconds, reading, tilt, accel_noise, gyro_noise in segments:
        n = int(seconds * 500)
        t.append(t0 + np.arange(n) / 500.0)
        f.append(reading * np.array([0.0, np.sin(tilt), np.cos(tilt)]) + accel_noise * rng.standard_normal((n, 3)))
        w.append(gyro_noise * rng.standard_normal((n, 3)))
        still.append(np.full(n, accel_noise < 0.05 and gyro_noise < 0.01))
        t0 += seconds
    return np.concatenate(t), np.concatenate(f), np.concatenate(w), np.concatenate(still)


def test_the_accelerometer_scale_is_its_reading_at_rest_not_in_flight():
    """A z axis reading 0.6 % low: at rest before take-off (2 s) and after landing (1.5 s, tilted
    3°), with a hover between whose vibration reads higher still; the scale is g over the rest's
    reading (the hover left out) within 2e-4, from the rest's samples only."""
    from uwb_ibe.importing import accelerometer_scale, rest_samples
    from uwb_ibe.protocol.rotation import STANDARD_GRAVITY

    rng = np.random.default_rng(4)
    low = STANDARD_GRAVITY / 1.006
    t, f, w, still = _imu_segments(rng, [(2.0, low, 0.0, 0.01, 0.003), (6.0, low * 1.004, 0.02, 0.3, 0.2),
                                         (1.5, low, math.radians(3.0), 0.01, 0.003)])
    rest = rest_samples(t, f, w)
    assert not np.any(rest & ~still) and rest.sum() >= 0.8 * still.sum()
    scale, n = accelerometer_scale(t, f, w)
    assert scale == pytest.approx(1.006, abs=2e-4) and n == rest.sum()


@pytest.mark.parametrize("segment", [(3.0, 9.81, 0.0, 0.3, 0.01),             # vibrating (motors on)
                                     (3.0, 9.81, 0.0, 0.01, 0.2),             # turning
                                     (3.0, 9.81, math.radians(30), 0.01, 0.003)],  # resting tilted 30°
                         ids=["vibrating", "turning", "tilted"])
def test_a_vehicle_that_is_not_at_rest_upright_calibrates_nothing(segment):
    from uwb_ibe.importing import accelerometer_scale, rest_samples

    t, f, w, _ = _imu_segments(np.random.default_rng(5), [segment])
    assert not rest_samples(t, f, w).any()
    assert accelerometer_scale(t, f, w) == (1.0, 0)


def test_a_reading_at_rest_far_from_g_is_kept_as_logged_with_a_warning(caplog):
    """5 m/s² at rest is no scale error (a unit, an axis): the scale stays 1 and a warning names it."""
    from uwb_ibe.importing import accelerometer_scale

    t, f, w, _ = _imu_segments(np.random.default_rng(6), [(2.0, 5.0, 0.0, 0.01, 0.003)])
    with caplog.at_level("WARNING", logger="uwb_ibe.importing"):
        assert accelerometer_scale(t, f, w) == (1.0, 0)
    assert "5.000 m/s² at rest" in caplog.text and "kept as logged" in caplog.text


def test_the_util_tdoa_flights_accelerometer_is_scaled_by_its_rest_unless_raw(tmp_path):
    """A UTIL flight (it stands still after landing): the import's lap logs hold the logged
    accelerometer with its z axis times the scale the rest gives (within 0.1 % of g), x and y as
    logged; with --raw-accel exactly as logged."""
    from uwb_ibe.crazyflie import read_crazyflie_logs
    from uwb_ibe.importing import accelerometer_scale

    d = _util_tdoa()
    flight = UTIL_FLIGHTS[0]
    rec = read_crazyflie_logs([d / flight], d / "anchors.csv")
    scale, n = accelerometer_scale(rec.imu_time, rec.accel, rec.gyro)
    assert n >= 100 and 1.0 < scale < 1.01
    laps = {}
    for flag in ([], ["--raw-accel"]):
        out = tmp_path / ("raw" if flag else "scaled")
        res = CliRunner().invoke(main, ["import", "crazyflie", str(d / flight), "--anchors", str(d / "anchors.csv"),
                                        "--out", str(out), "--gate=-1.5,0,1.5", "--gate-radius", "0.7",
                                        "--airborne-above", "0.3", *flag])
        assert res.exit_code == 0, res.output
        assert ("accelerometer z scaled by" in res.output) == (not flag)
        laps[bool(flag)] = read_recorded_flight(out)[1][0]
    assert np.array_equal(laps[True]["imu_time"], laps[False]["imu_time"])
    np.testing.assert_allclose(laps[False]["accel"], laps[True]["accel"] * np.array([1.0, 1.0, scale]), rtol=1e-12)
    i = np.searchsorted(rec.imu_time, laps[True]["imu_time"][0])
    np.testing.assert_allclose(laps[True]["accel"][:50], rec.accel[i:i + 50], rtol=1e-12)
