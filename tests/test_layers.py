"""The layering rules of docs/architecture.md, over every import of every module (the AST, so
imports inside functions count too): protocol needs nothing of ours, onboard and offboard need
protocol only, sim needs protocol only, uwb_ibe wires them."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent
OURS = {"protocol", "onboard", "offboard", "sim", "uwb_ibe", "benchmarks", "tests", "examples"}
ALLOWED = {  # package → the packages of ours it may import
    "protocol": set(),
    "onboard": {"protocol"},
    "offboard": {"protocol"},
    "sim": {"protocol"},
    "uwb_ibe": {"protocol", "onboard", "offboard", "sim"},
}


def imported_packages(source: str) -> set:
    """Top-level packages imported anywhere in ``source`` (absolute imports; relative ones stay
    inside the package and are reported as '.')."""
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            found.add("." if node.level else node.module.split(".")[0])
    return found


def test_the_import_finder_sees_imports_inside_functions():
    src = "import numpy\ndef f():\n    from uwb_ibe.sim.world import World\n    import uwb_ibe.onboard.runner as r\n"
    assert imported_packages(src) == {"numpy", "sim", "onboard"}


@pytest.mark.parametrize("package", sorted(ALLOWED))
@pytest.mark.slow
def test_package_imports_only_what_its_layer_allows(package):
    files = sorted((ROOT / package).rglob("*.py"))
    assert files
    bad = []
    for f in files:
        ours = (imported_packages(f.read_text()) & OURS) - {package}
        bad += [f"{f.relative_to(ROOT)} imports {p}" for p in sorted(ours - ALLOWED[package])]
        assert "." not in imported_packages(f.read_text()), f"{f}: use absolute imports"
    assert not bad, "; ".join(bad)


# import name → distribution name, where they differ
_DIST = {"zmq": "pyzmq", "yaml": "pyyaml"}


def test_every_third_party_import_of_the_packages_is_a_declared_dependency():
    """What the runtime packages import is in pyproject's dependencies (tomli with its
    python_version < '3.11' marker: uwb_ibe.sim.scenario falls back to it below 3.11)."""
    import sys

    try:
        import tomllib
    except ModuleNotFoundError:  # pragma: no cover
        tomllib = pytest.importorskip("tomli")
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    declared = {}
    for d in deps:
        name = d.split(";")[0].split(">")[0].split("=")[0].split("<")[0].strip().lower()
        declared[name] = d
    stdlib = set(sys.stdlib_module_names) | {"__future__"}
    for package in ALLOWED:
        for f in (ROOT / package).rglob("*.py"):
            for name in imported_packages(f.read_text()) - OURS - stdlib - {"."}:
                dist = _DIST.get(name, name).lower()
                assert dist in declared, f"{f.relative_to(ROOT)} imports {name}, not a dependency in pyproject.toml"
    assert "python_version < '3.11'" in declared["tomli"]
