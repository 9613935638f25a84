import pytest
"""`uwb-ibe compare`: runs, summary table, plot; the summary's arithmetic against the run files."""
import csv
import json

import numpy as np
from click.testing import CliRunner

from uwb_ibe.cli import main


@pytest.mark.slow
def test_compare_writes_runs_table_and_png(tmp_path):
    res = CliRunner().invoke(main, ["compare", "--setup", "A", "--frameworks", "base,mc", "--seeds", "2",
                                    "--iterations", "2", "--window", "2:2", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    docs = {(fw, s): json.loads((tmp_path / fw / f"seed{s}" / "metrics.json").read_text())
            for fw in ("base", "mc") for s in (0, 1)}
    rows = {r["framework"]: r for r in csv.DictReader(open(tmp_path / "summary.csv"))}
    for fw in ("base", "mc"):
        expect = np.mean([docs[(fw, s)]["iterations"][1]["mae_xi"] for s in (0, 1)])
        assert float(rows[fw]["mae_xi"]) == np.float64(expect)
    expect_gain = 100 * (1 - float(rows["mc"]["mae_xi"]) / float(rows["base"]["mae_xi"]))
    assert abs(float(rows["mc"]["mae_xi_vs_base"]) - expect_gain) < 1e-9
    assert "| mc | 2 | 2-2 |" in (tmp_path / "summary.md").read_text()
    png = (tmp_path / "laps.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_compare_rejects_unknown_framework_and_bad_window(tmp_path):
    r = CliRunner().invoke(main, ["compare", "--frameworks", "base,nope", "--out", str(tmp_path)])
    assert r.exit_code != 0 and "nope" in r.output
    r = CliRunner().invoke(main, ["compare", "--iterations", "3", "--window", "2:9", "--out", str(tmp_path)])
    assert r.exit_code != 0 and "--window" in r.output
