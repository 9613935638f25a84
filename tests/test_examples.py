"""Every script in examples/ runs (a short run each) and prints what it says it does."""
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent


def _run(script, *args, cwd):
    res = subprocess.run([sys.executable, str(ROOT / "examples" / script), *args], cwd=cwd, capture_output=True,
                         text=True, timeout=300, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin",
                                                      "MPLBACKEND": "Agg"})
    assert res.returncode == 0, res.stderr
    return res.stdout


def test_every_example_is_listed_and_tested():
    scripts = {p.name for p in (ROOT / "examples").glob("*.py")}
    readme = (ROOT / "examples" / "README.md").read_text()
    assert scripts == {"fly_simulator.py", "replay_offboard.py", "plot_profiles.py"}
    assert all(f"`{s}`" in readme for s in scripts)


@pytest.mark.slow
def test_fly_simulator(tmp_path):
    out = _run("fly_simulator.py", "--laps", "1", cwd=tmp_path)
    assert "lap 1:" in out and "MAE ξ" in out


@pytest.mark.slow
def test_replay_offboard(tmp_path):
    out = _run("replay_offboard.py", "--laps", "1", "--framework", "mc", "--out", "r", cwd=tmp_path)
    assert "lap 1: updated" in out
    assert (tmp_path / "r" / "replay" / "theta_0001.npz").exists()


@pytest.mark.slow
def test_plot_profiles(tmp_path):
    out = _run("plot_profiles.py", "--laps", "2", "--out", "p.png", cwd=tmp_path)
    assert "lap 2: MAE ξ" in out
    assert (tmp_path / "p.png").stat().st_size > 10_000


def test_the_examples_use_only_the_library_api():
    """Each example imports the standard library and ``uwb_ibe`` itself, nothing deeper."""
    import ast

    for script in (ROOT / "examples").glob("*.py"):
        for node in ast.walk(ast.parse(script.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module] if isinstance(node, ast.ImportFrom) else [])
            for name in names:
                top = name.split(".")[0]
                assert name == "uwb_ibe" or top in sys.stdlib_module_names, (script.name, name)
