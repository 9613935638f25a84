"""`uwb-ibe demo` (uwb_ibe.demo): a server and two vehicles as processes on loopback, and its
report against the runs' own metrics."""
import json

import pytest

from uwb_ibe.demo import demo_table


def _doc(xi, xi_dot):
    return {"iterations": [{"iteration": k + 1, "mae_xi": a, "mae_xi_dot": b, "offboard_latency_s": 0.01 * (k + 1)}
                           for k, (a, b) in enumerate(zip(xi, xi_dot))]}


def test_the_report_is_each_lap_and_the_mean_of_the_last_half():
    docs = {"base": _doc([0.3, 0.2, 0.2, 0.24], [0.4, 0.3, 0.3, 0.3]), "ribe": _doc([0.3, 0.1, 0.05, 0.07], [0.4, 0.2, 0.1, 0.1])}
    text = demo_table(docs, "ribe", 0, 4)
    rows = [line.split() for line in text.splitlines() if line[:3].strip().isdigit()]
    assert [float(r[2]) for r in rows] == [0.3, 0.1, 0.05, 0.07] and rows[3][5:] == ["0.040", "s"]
    # last 2 laps: base (0.2 + 0.24)/2 = 0.22, ribe (0.05 + 0.07)/2 = 0.06: 73 % lower
    assert text.rstrip().endswith("MAE ξ 0.220 m (base) → 0.060 m (ribe), 73 % lower")


@pytest.mark.slow
def test_the_demo_runs_two_processes_against_a_server_and_reports_their_metrics(tmp_path):
    from click.testing import CliRunner

    from uwb_ibe.cli import main

    res = CliRunner().invoke(main, ["demo", "--out", str(tmp_path), "--iterations", "2"])
    assert res.exit_code == 0, res.output
    docs = {fw: json.loads((tmp_path / fw / "metrics.json").read_text()) for fw in ("base", "ribe")}
    assert [len(d["iterations"]) for d in docs.values()] == [2, 2]
    assert demo_table(docs, "ribe", 0, 2) in res.output  # the report is the runs' own numbers
    assert "offboard_latency_s" in docs["ribe"]["iterations"][0]  # lap 1 was learned by the server
