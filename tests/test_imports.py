"""What a process loads, each check in a fresh interpreter: torch only where the MAP's autodiff
reference runs, never on the vehicle's path (``onboard fly``, ``onboard replay``) nor on the
server's (the lap workers' warm-up); and ``offboard serve`` binds before it loads the lap
pipeline (numba, scipy)."""
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent

VEHICLE_MODULES = sorted(
    [f"uwb_ibe.{p.parent.name}.{p.stem}" for package in ("onboard", "protocol") for p in (ROOT / package).glob("*.py")
     if p.stem != "__init__"]
    + ["uwb_ibe.flight", "uwb_ibe.sim_source", "uwb_ibe.fast_loop", "uwb_ibe.onboard_replay"])


def loaded_after(code: str, *modules: str) -> set:
    """The names of ``modules`` in sys.modules after a fresh interpreter (in the repository's root)
    has run ``code``."""
    probe = f"{code}\nimport sys\nprint(' '.join(m for m in {list(modules)!r} if m in sys.modules))"
    res = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    return set(res.stdout.split())


@pytest.mark.slow
def test_the_probe_sees_torch_where_the_autodiff_reference_runs():
    assert loaded_after("import uwb_ibe.offboard.spline_map", "torch") == set()
    assert loaded_after("import uwb_ibe.offboard.map_problem as mp\nmp._batched()", "torch") == {"torch"}


def test_the_vehicles_path_never_imports_torch(tmp_path):
    assert "uwb_ibe.onboard.runner" in VEHICLE_MODULES and "uwb_ibe.protocol.messages" in VEHICLE_MODULES
    imports = "\n".join(f"import {m}" for m in VEHICLE_MODULES)
    assert loaded_after(imports, "torch") == set()
    fly = (f"{imports}\nfrom click.testing import CliRunner\nfrom uwb_ibe.cli import main\n"
           f"res = CliRunner().invoke(main, ['onboard', 'fly', '--framework', 'base', '--iterations', '1', "
           f"'--out', {str(tmp_path)!r}, '--quiet'])\nassert res.exit_code == 0, res.output")
    assert loaded_after(fly, "torch") == set()
    assert (tmp_path / "metrics.json").is_file()


def test_the_server_listens_before_loading_the_lap_pipeline_and_its_workers_load_no_torch():
    """What `offboard serve` runs up to its `listening` line (uwb_ibe/cli.py's offboard_serve),
    then what a lap worker runs at its start."""
    serve = ("import uwb_ibe.cli, zmq\nfrom uwb_ibe.offboard.server import OffboardServer\nfrom uwb_ibe.offboard.state import StateError\n"
             "from uwb_ibe.offboard.workers import LapPool, default_workers\n"
             "from uwb_ibe.protocol.transport import CurveKeyError, is_loopback_endpoint, server_curve\n"
             "OffboardServer('tcp://127.0.0.1:*', workers=0).close()")
    assert loaded_after(serve, "torch", "numba", "scipy", "uwb_ibe.offboard.session") == set()
    assert loaded_after("from uwb_ibe.offboard import frameworks\nframeworks.warm_up()", "torch") == set()


def test_each_module_loads_once_as_uwb_ibe_x_from_this_checkout(tmp_path):
    """From the repository's root (on sys.path, so its protocol/, sim/, onboard/, offboard/ folders
    would import under their bare names too) the library, the CLI and a flight load each of our
    modules once, as uwb_ibe.X (pyproject.toml's package-dir), and from this checkout's files."""
    import json

    probe = ("import json, sys\nimport uwb_ibe.protocol.bias, uwb_ibe.cli\nfrom click.testing import CliRunner\n"
             f"res = CliRunner().invoke(uwb_ibe.cli.main, ['onboard', 'fly', '--framework', 'base', '--iterations', '1', "
             f"'--out', {str(tmp_path)!r}, '--quiet'])\nassert res.exit_code == 0, res.output\n"
             "print(json.dumps({m: getattr(v, '__file__', None) for m, v in list(sys.modules.items()) "
             "if m.split('.')[0] in ('uwb_ibe', 'protocol', 'sim', 'onboard', 'offboard')}))")
    res = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    files = json.loads(res.stdout.splitlines()[-1])
    assert not [m for m in files if not m.startswith("uwb_ibe")], sorted(files)
    assert {"uwb_ibe.protocol.bias", "uwb_ibe.sim.world", "uwb_ibe.onboard.runner", "uwb_ibe.cli"} <= set(files)
    for module, file in files.items():
        parts = module.split(".")
        folder = parts[1] if len(parts) > 1 and parts[1] in ("protocol", "sim", "onboard", "offboard") else None
        where = ROOT / folder if folder else ROOT / "uwb_ibe"
        inner = parts[2:] if folder else parts[1:]
        expected = {where.joinpath(*inner).with_suffix(".py"), where.joinpath(*inner, "__init__.py")}
        assert file is not None and Path(file).resolve() in {p.resolve() for p in expected}, (module, file)
