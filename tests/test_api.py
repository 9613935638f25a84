"""The library API (``import uwb_ibe``): its names, its cheap import, its BLAS threads, and its
entry points against the functions they wrap."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

import uwb_ibe

ROOT = Path(__file__).resolve().parents[1]


def _fresh(code: str, **env) -> str:
    import os

    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                         env={**{k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")},
                              "PYTHONPATH": str(ROOT), **env})
    assert res.returncode == 0, res.stderr
    return res.stdout.strip().splitlines()[-1]


def test_every_api_name_resolves_and_an_unknown_one_is_an_attribute_error():
    from uwb_ibe import api

    assert set(uwb_ibe.__all__) == set(api.__all__)
    for name in uwb_ibe.__all__:
        assert getattr(uwb_ibe, name) is getattr(api, name)
        assert name in dir(uwb_ibe)
    with pytest.raises(AttributeError, match="no attribute 'flyy'"):
        uwb_ibe.flyy  # noqa: B018
    # a submodule of that name would replace the function once imported (import sets the attribute)
    import pkgutil

    assert not set(uwb_ibe.__all__) & {m.name for m in pkgutil.iter_modules(uwb_ibe.__path__)}


def test_importing_the_package_loads_nothing_heavy():
    loaded = json.loads(_fresh("import sys, json, uwb_ibe; "
                               "print(json.dumps([m for m in ('numpy', 'torch', 'uwb_ibe.sim', 'uwb_ibe.onboard', 'uwb_ibe.offboard') "
                               "if m in sys.modules]))"))
    assert loaded == []


def test_an_entry_point_runs_blas_single_threaded_unless_the_user_says_otherwise():
    code = ("import numpy, json, uwb_ibe; from threadpoolctl import threadpool_info; "
            "before = max(i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas'); "
            "uwb_ibe.load_scenario('A'); import os; "
            "print(json.dumps([before, [i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas'], "
            "os.environ['OPENBLAS_NUM_THREADS']]))")
    before, after, env = json.loads(_fresh(code))
    assert set(after) == {1} and env == "1"  # this process, and the processes it starts
    import os

    if (os.cpu_count() or 1) > 1:
        assert before > 1  # numpy was loaded multi-threaded: the entry point, not the import, set it
    _, after, env = json.loads(_fresh(code, OPENBLAS_NUM_THREADS="2", OMP_NUM_THREADS="2"))
    assert set(after) == {2} and env == "2"


def test_fly_is_the_simulated_flight_and_learns_against_an_in_process_server():
    from uwb_ibe.sim.scenario import load_scenario
    from uwb_ibe.compare import fly_run
    from uwb_ibe.flight import fly

    keys = ("mae_p", "mae_v", "mae_xi", "mae_xi_dot")
    direct = fly(load_scenario("A"), "base", 1, 3).iterations
    api = uwb_ibe.fly("A", "base", 1, 3).iterations
    assert [[r[k] for k in keys] for r in api] == [[r[k] for k in keys] for r in direct]
    # an offboard framework without a server: a loopback one, as a campaign's run has
    doc, _ = fly_run("A", "mc", 0, 2)
    api = uwb_ibe.fly(uwb_ibe.load_scenario("A"), "mc", 2, 0).iterations
    assert [[r[k] for k in keys] for r in api] == [[r[k] for k in keys] for r in doc["iterations"]]
    assert api[1]["mae_xi"] < api[0]["mae_xi"]  # lap 2 flew the θ the server learned from lap 1


def test_replay_and_replay_offboard_read_what_fly_recorded(tmp_path):
    from uwb_ibe.offboard.replay import replay as pipeline
    from uwb_ibe.onboard.sources import read_recorded_flight
    from uwb_ibe.protocol.logfiles import lap_files
    from uwb_ibe.onboard_replay import replay_flight

    logs = tmp_path / "logs"
    uwb_ibe.fly("A", "base", 2, 0, save_logs=logs)
    doc = uwb_ibe.replay(logs, "base")
    assert doc["iterations"] and [r["mae_p"] for r in doc["iterations"]] == [
        r["mae_p"] for r in replay_flight(logs, "base")["iterations"]]
    with pytest.raises(Exception, match="accel_std"):
        uwb_ibe.replay(logs, "ribe", tuning={"accel_std": -1.0})
    api = uwb_ibe.replay_offboard(logs, "mc", tmp_path / "a")
    hello, _ = read_recorded_flight(logs)
    direct = pipeline(hello, lap_files(logs), tmp_path / "b", framework="mc")
    assert [s["status"] for s in api] == [s["status"] for s in direct] == ["updated", "updated"]
    import numpy as np

    for j in (1, 2):
        a, b = (np.load(tmp_path / d / f"theta_{j:04d}.npz") for d in "ab")
        assert np.array_equal(a["theta_mean"], b["theta_mean"])


def test_the_sources_and_pipelines_are_the_protocols_outside_code_implements():
    from uwb_ibe.offboard.frameworks import PIPELINES, LapPipeline
    from uwb_ibe.onboard.sources import RecordedSource, SensorSource
    from uwb_ibe.sim_source import SimulatorSource

    assert all(isinstance(p, LapPipeline) for p in PIPELINES.values())
    assert issubclass(RecordedSource, SensorSource) and issubclass(SimulatorSource, SensorSource)

    class NoSteps:  # a source written outside: one method
        def next_step(self, command):
            return None

    assert isinstance(NoSteps(), SensorSource) and not isinstance(object(), SensorSource)
