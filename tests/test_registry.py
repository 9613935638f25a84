"""The framework registry (uwb_ibe.protocol.frameworks), the typed tuning (uwb_ibe.protocol.tuning) and the
generated docs: one definition, every other list derived from it and checked here."""
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from uwb_ibe.offboard.frameworks import PIPELINES
from uwb_ibe.offboard.session import Session
from uwb_ibe.protocol.tuning import VEHICLE_FILTER_KEYS
from uwb_ibe.onboard.estimators import ONBOARD_ESTIMATORS, make_estimator
from uwb_ibe.protocol.docgen import blocks, render
from uwb_ibe.protocol.frameworks import FRAMEWORK_NAMES, FRAMEWORKS, OFFBOARD, ONBOARD, Framework, framework_names
from uwb_ibe.protocol.logfiles import lap_files, read_message
from uwb_ibe.protocol.messages import SCHEMAS, ProtocolError
from uwb_ibe.protocol.tuning import IbeTuning, RibeTuning, RlsTuning, TuningError, parse_tuning, tuning_keys
from uwb_ibe.sim.scenario import load_scenario
from uwb_ibe.cli import main
from uwb_ibe.flight import hello_body

ROOT = Path(__file__).parent.parent


def test_both_sides_cover_the_registry_exactly():
    assert set(ONBOARD_ESTIMATORS) == set(framework_names(ONBOARD))
    assert set(PIPELINES) == set(framework_names(OFFBOARD))
    assert set(framework_names(ONBOARD)) | set(framework_names(OFFBOARD)) == set(FRAMEWORK_NAMES)


def test_protocol_and_cli_lists_are_the_registry():
    assert SCHEMAS["hello"]["framework"].choices == FRAMEWORK_NAMES
    assert SCHEMAS["welcome"]["framework"].choices == FRAMEWORK_NAMES
    fly = main.commands["onboard"].commands["fly"]
    choice = next(p for p in fly.params if p.name == "framework").type.choices
    assert tuple(choice) == FRAMEWORK_NAMES
    replay = main.commands["offboard"].commands["replay"]
    assert tuple(next(p for p in replay.params if p.name == "framework").type.choices) == framework_names(OFFBOARD)
    demo = main.commands["demo"]
    assert tuple(next(p for p in demo.params if p.name == "framework").type.choices) == framework_names(OFFBOARD)


def test_every_help_text_names_every_framework():
    text = CliRunner().invoke(main, ["onboard", "fly", "--help"], terminal_width=400).output
    for name in FRAMEWORK_NAMES:
        assert f"{name}:" in text.replace("\n", " "), name


@pytest.mark.parametrize("bad", [
    dict(runs="sideways"), dict(applies=("mean", "skew")), dict(runs=OFFBOARD, applies=()),
    dict(ground_truth="oracle"), dict(runs=OFFBOARD, applies=("mean",), tuning=None),
    dict(runs=ONBOARD, tuning=RlsTuning)])
def test_registry_entries_are_checked(bad):
    kwargs = dict(name="x", runs=ONBOARD, description="d")
    kwargs.update(bad)
    with pytest.raises(ValueError):
        Framework(**kwargs)


def test_estimator_factory_of_every_framework():
    sc = load_scenario("A")
    from uwb_ibe.protocol.path import ReferencePath

    path = ReferencePath(sc.waypoints)
    for name in FRAMEWORK_NAMES:
        est = make_estimator(name, path, sc.anchor_positions, position=sc.waypoints[0])
        assert np.allclose(est.p, sc.waypoints[0])
    with pytest.raises(ValueError, match="unknown framework 'nope'"):
        make_estimator("nope", path, sc.anchor_positions)


# ---------------------------------------------------------------- generated docs
def _docs_with_blocks():
    files = [f for f in ROOT.rglob("*.md") if ".venv" not in f.parts and "<!-- generated:" in f.read_text()]
    assert len(files) >= 2
    return files


def test_generated_tables_in_the_docs_are_current():
    for f in _docs_with_blocks():
        text = f.read_text()
        assert render(text) == text, f"{f} is stale: run python -m uwb_ibe.protocol.docgen {f.relative_to(ROOT)}"
    readme = (ROOT / "protocol" / "README.md").read_text()
    for name in blocks():
        assert f"<!-- generated:{name} -->" in readme, name


def test_docgen_rewrites_a_stale_block_and_refuses_an_unknown_one():
    stale = "x\n<!-- generated:frameworks -->\n| old |\n<!-- /generated -->\ny\n"
    new = render(stale)
    assert "| old |" not in new and "`ribe-var`" in new and new.startswith("x\n") and new.endswith("y\n")
    with pytest.raises(ValueError, match="unknown generated block"):
        render("<!-- generated:nothing -->\n<!-- /generated -->")


# ---------------------------------------------------------------- tuning
def test_parse_tuning_defaults_and_types():
    t = parse_tuning(RibeTuning, {})
    assert t == RibeTuning() and t.forgetting == 0.9 and t.vote_window == 9
    t = parse_tuning(RibeTuning, {"vote_window": 5.0, "uwb_std": 1, "forgetting": 1})
    assert t.vote_window == 5 and type(t.vote_window) is int
    assert t.uwb_std == 1.0 and type(t.uwb_std) is float


@pytest.mark.parametrize("cls, mapping, words", [
    (RibeTuning, {"vote_window": 2.5}, "vote_window must be a whole number"),
    (RibeTuning, {"uwb_std": True}, "uwb_std must be a number"),
    (RibeTuning, {"uwb_std": "0.05"}, "uwb_std must be a number"),
    (RibeTuning, {"uwb_std": None}, "uwb_std must be a number"),
    (RibeTuning, {"uwb_std": float("nan")}, "uwb_std must be a finite number"),
    (RibeTuning, {"uwb_std": 0.0}, "uwb_std must be >= 0.0001 m"),
    (RibeTuning, {"forgetting": 1.5}, "forgetting must be <= 1"),
    (RibeTuning, {"forgetting": 0.0}, "forgetting must be > 0"),
    (RlsTuning, {"accel_std": 3.4}, "accel_std are not taken by this framework"),
    (RibeTuning, {"bias_control_points": 6}, "bias_control_points are not taken"),
    (IbeTuning, {"bias_control_points": 3}, "bias_control_points must be >= 4"),
    (IbeTuning, {"vote_window": 9}, "vote_window are not taken"),
])
def test_parse_tuning_names_the_bad_key(cls, mapping, words):
    with pytest.raises(TuningError, match=words):
        parse_tuning(cls, mapping)


def test_session_validates_tuning_in_one_place():
    sc = load_scenario("A")
    hello = hello_body(sc, "mc")
    assert set(hello["tuning"]) == {"n_prior_samples"}  # mc takes no sensor noise
    Session("v", hello)
    hello["tuning"]["uwb_std"] = 0.05
    with pytest.raises(ProtocolError, match=r"hello.tuning.*uwb_std.*framework mc") as exc:
        Session("v", hello)
    assert exc.value.code == "bad_field"
    ribe = hello_body(sc, "ribe")
    assert set(ribe["tuning"]) <= set(tuning_keys(RibeTuning)) and "uwb_std" in ribe["tuning"]
    ribe["tuning"]["knot_spacing"] = -1.0
    with pytest.raises(ProtocolError, match="knot_spacing must be >= 0.05 s"):
        Session("v", ribe)


def test_every_offboard_framework_session_takes_the_hello_the_vehicle_sends():
    sc = load_scenario("B")
    for name in framework_names(OFFBOARD):
        s = Session("v", hello_body(sc, name))
        assert isinstance(s.tuning, FRAMEWORKS[name].tuning)
        assert s.filter.mean[0].prior_weight.shape == (50, 50)


# ---------------------------------------------------------------- every framework flies
@pytest.mark.slow
def test_every_framework_the_cli_accepts_flies_one_lap_and_saves_its_logs(tmp_path):
    from uwb_ibe.compare import local_server

    names = FRAMEWORK_NAMES
    with local_server() as endpoint:
        for name in names:
            out, logs = tmp_path / name / "out", tmp_path / name / "logs"
            args = ["onboard", "fly", "--setup", "A", "--framework", name, "--iterations", "1", "--quiet",
                    "--out", str(out), "--save-logs", str(logs)]
            if FRAMEWORKS[name].needs_server:
                args += ["--server", endpoint, "--vehicle-id", f"every-{name}"]
            res = CliRunner().invoke(main, args, catch_exceptions=False)
            assert res.exit_code == 0, (name, res.output)
            hello = read_message(logs / "hello.msgpack", "hello")["body"]
            assert hello["framework"] == name
            assert set(hello["tuning"]) <= set(tuning_keys(FRAMEWORKS[name].tuning or RibeTuning)) | set(
                VEHICLE_FILTER_KEYS)
            laps = lap_files(logs)
            assert [p.name for p in laps] == ["lap_0001.msgpack"]
            lap = read_message(laps[0], "iteration_log")["body"]
            assert lap["iteration"] == 1 and lap["range"].size > 1000


def test_the_hardware_keys_are_taken_by_ribe_and_ignored_by_the_others():
    """offset_deviation_std and baro_offset_prior_std describe the hardware: ribe takes them (with
    their bounds), every other framework's tuning accepts and ignores them; any other unknown
    key is still refused."""
    from uwb_ibe.protocol.tuning import HARDWARE_KEYS, IbeTuning, RibeThesisTuning, RlsTuning, TuningError

    hardware = {"offset_deviation_std": 0.03, "baro_offset_prior_std": 0.02}
    assert set(hardware) == set(HARDWARE_KEYS)
    t = parse_tuning(RibeTuning, hardware)
    assert (t.offset_deviation_std, t.baro_offset_prior_std) == (0.03, 0.02)
    for cls in (RibeThesisTuning, IbeTuning, RlsTuning):
        assert parse_tuning(cls, hardware) == cls()
    with pytest.raises(TuningError, match="offset_deviation_std"):
        parse_tuning(RibeTuning, {"offset_deviation_std": -1.0})
    with pytest.raises(TuningError, match="not taken"):
        parse_tuning(RibeThesisTuning, {**hardware, "huber_scale": 2.0})
