"""Campaigns on Dask (uwb_ibe.campaign): a LocalCluster of 2 workers gives the runs of the serial
run, written as they arrive; an interrupted results campaign resumes; a failing job and an
unreachable scheduler are one clear error."""
import json

import numpy as np
import pytest
from click.testing import CliRunner

from uwb_ibe.campaign import CampaignError, cluster_client, run_jobs
from uwb_ibe.cli import main
from uwb_ibe.compare import run_many, run_one

#: what differs between two flights of the same run: wall-clock times and the link's latencies
CLOCK_KEYS = {"wall_time_s", "offboard_latency_s"}


def _deterministic(doc):
    rows = [{k: v for k, v in r.items() if k not in CLOCK_KEYS and k != "offboard"} for r in doc["iterations"]]
    offboard = [{k: v for k, v in r.get("offboard", {}).items() if not k.startswith("time_")} for r in doc["iterations"]]
    return {**{k: v for k, v in doc.items() if k not in CLOCK_KEYS and k != "iterations"},
            "iterations": rows, "offboard": offboard}


@pytest.mark.slow
def test_a_campaign_on_two_local_workers_equals_the_serial_runs(tmp_path):
    arrived = []
    docs = run_many("A", ["base", "mc"], [0, 1], 2, out=tmp_path, workers=2,
                    progress=lambda k, n, fw, seed, doc: arrived.append(
                        (k, (tmp_path / fw / f"seed{seed}" / "metrics.json").exists())))
    # written as they arrived, progress counted 1..4
    assert [k for k, _ in arrived] == [1, 2, 3, 4] and all(written for _, written in arrived)
    for fw in ("base", "mc"):
        for seed in (0, 1):
            serial = run_one("A", fw, seed, 2)
            on_disk = json.loads((tmp_path / fw / f"seed{seed}" / "metrics.json").read_text())
            assert _deterministic(docs[(fw, seed)]) == _deterministic(serial) == _deterministic(on_disk)
    theta = np.load(tmp_path / "mc" / "seed0" / "theta.npz")
    from uwb_ibe.sim.scenario import load_scenario

    assert theta["theta_mean"].shape == (load_scenario("A").n_anchors, 50) and str(theta["kind"]) == "piecewise_linear"


def _fails_on_three(x):
    if x == 3:
        raise ValueError("three is not allowed")
    return x * x


def test_a_failing_job_is_one_error_naming_it_and_the_results_before_it_stay():
    got = {}
    with cluster_client(workers=1) as client:
        with pytest.raises(CampaignError, match=r"run 3 failed: ValueError: three is not allowed"):
            run_jobs(client, _fails_on_three, [1, 2, 3, 4], lambda job, r: got.update({job: r}))
        assert run_jobs(client, _fails_on_three, [5, 6], lambda job, r: got.update({job: r})) == 2
    assert got[5] == 25 and got[6] == 36 and 3 not in got


@pytest.mark.slow
def test_a_port_that_accepts_and_stays_silent_is_one_line_within_30_s(tmp_path):
    """Another service's port (it accepts a connection and never speaks Dask): one line and a
    non-zero exit within the scheduler timeout, not a wait for ever."""
    import socket
    import threading
    import time

    from click.testing import CliRunner

    from uwb_ibe.cli import main

    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(4)
    accepted, stop = [], threading.Event()

    def accept():
        listener.settimeout(0.2)
        while not stop.is_set():
            try:
                accepted.append(listener.accept()[0])
            except OSError:
                pass

    threading.Thread(target=accept, daemon=True).start()
    port = listener.getsockname()[1]
    try:
        t0 = time.monotonic()
        res = CliRunner().invoke(main, ["compare", "--setup", "A", "--frameworks", "base", "--seeds", "1",
                                        "--iterations", "1", "--scheduler", f"tcp://127.0.0.1:{port}",
                                        "--out", str(tmp_path)])
        waited = time.monotonic() - t0
    finally:
        stop.set()
        listener.close()
    assert res.exit_code != 0 and waited < 30 and accepted, (res.output, waited)
    assert "no Dask handshake within" in res.output and "Traceback" not in res.output, res.output


@pytest.mark.slow
def test_an_unreachable_scheduler_is_one_line(tmp_path):
    from tests.util import free_port

    res = CliRunner().invoke(main, ["compare", "--frameworks", "base", "--seeds", "1", "--iterations", "2",
                                    "--scheduler", f"tcp://127.0.0.1:{free_port()}", "--out", str(tmp_path)])
    assert res.exit_code == 1
    assert "no Dask scheduler answers at tcp://127.0.0.1:" in res.output and "Traceback" not in res.output
    res = CliRunner().invoke(main, ["results", "--scheduler", "127.0.0.1:8786", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "not a Dask scheduler address" in res.output
