"""Realtime mode: the control loop never waits on the network."""
import logging
import threading
import time

import pytest

from uwb_ibe.onboard.link import LinkClient
from uwb_ibe.sim.scenario import load_scenario
from uwb_ibe.flight import fly, hello_body

from tests.util import free_port as _free_port, link_notices, start_server


def _serve(endpoint):
    proc = start_server("--bind", endpoint, "--quiet")
    assert proc.endpoint == endpoint
    return proc


@pytest.mark.slow
def test_server_away_20_s_mid_flight(caplog):
    """5 realtime laps (~57 s); the server is stopped 3 s into lap 2 for 20 s and started again.
    The loop keeps 200 Hz on average, the laps without θ are marked degraded, learning resumes."""
    sc = load_scenario("A")
    endpoint = f"tcp://127.0.0.1:{_free_port()}"
    server = [_serve(endpoint)]
    events = []

    def on_lap(row):
        if row["iteration"] == 1:
            def outage():
                time.sleep(3.0)  # lap 1's θ arrives first
                server[0].terminate()
                server[0].wait()
                events.append(("down", time.monotonic()))
                time.sleep(20.0)
                server[0] = _serve(endpoint)
                events.append(("up", time.monotonic()))
            threading.Thread(target=outage, daemon=True).start()

    caplog.set_level(logging.INFO, logger="uwb_ibe.onboard.link")
    link = LinkClient(endpoint, "rt", hello_body(sc, "mc"), timeout_s=3.0, mode="realtime")
    t0 = time.monotonic()
    try:
        res = fly(sc, "mc", 5, seed=1, link=link, on_lap=on_lap)
    finally:
        link.close()
        server[0].terminate()
        server[0].wait(timeout=10)
    wall = time.monotonic() - t0
    rows = res.iterations
    assert [e[0] for e in events] == ["down", "up"]
    # the control rate: simulated time kept pace with the wall clock, and no step waited long
    assert res.sim_time_s / res.wall_time_s > 0.98
    print(f"worst step interval {1e3 * res.timing['worst_step_interval']:.1f} ms, "
          f"per lap {[round(1e3 * r['worst_step_interval_s'], 1) for r in rows]} ms, wall {wall:.1f} s")
    # no step waited on the network: a wait would last the link's 3 s timeout or the 20 s outage.
    # The bound leaves room for the scheduling of a loaded 2-core machine (a server restarting and
    # warming its worker beside the vehicle): per-lap worst steps of 19–191 ms measured here, with the code
    # before the compiled lap update as well (93–586 ms run alone), where 0.1 s failed now and then
    assert res.timing["worst_step_interval"] < 0.25, res.timing["worst_step_interval"]
    # lap 2 flew with θ(1) (it arrived before the outage); laps flown during the outage are degraded
    assert rows[1]["theta_from_lap"] == 1 and not rows[1].get("degraded")
    assert any(r.get("degraded") for r in rows[2:4])
    # learning resumed: the last lap flew with the θ of the lap before it
    assert rows[4]["theta_from_lap"] == 4 and not rows[4].get("degraded")
    notices = link_notices(caplog)
    assert any("answered again" in n for n in notices) and sum("has not answered" in n for n in notices) == 1
