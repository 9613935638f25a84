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
    assert res.exit_code != 0 and "A, B" in res.output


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


def test_every_command_has_help():
    for args in (["--help"], ["onboard", "--help"], ["onboard", "fly", "--help"], ["demo", "--help"],
                 ["offboard", "--help"], ["offboard", "serve", "--help"]):
        res = CliRunner().invoke(main, args)
        assert res.exit_code == 0 and "Usage" in res.output
