"""The layering rules of docs/architecture.md, over every import of every module (the AST, so
imports inside functions count too): protocol needs nothing of ours, onboard and offboard need
protocol only, sim needs protocol only, uwb_ibe wires them. The folders protocol/, sim/, onboard/
and offboard/ install as uwb_ibe.protocol, uwb_ibe.sim, uwb_ibe.onboard and uwb_ibe.offboard
(pyproject.toml's package-dir): a layer is the second part of such an import, and nothing anywhere
imports them under their bare folder names."""
import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent
#: the folders installed as uwb_ibe.<folder>
MAPPED = ("protocol", "onboard", "offboard", "sim")
OURS = {*MAPPED, "uwb_ibe", "benchmarks", "tests", "examples"}
ALLOWED = {  # layer → the layers of ours it may import
    "protocol": set(),
    "onboard": {"protocol"},
    "offboard": {"protocol"},
    "sim": {"protocol"},
    "uwb_ibe": {"protocol", "onboard", "offboard", "sim"},
}


def imported_modules(source: str) -> set:
    """Dotted names of the modules imported anywhere in ``source`` (absolute imports; ``from
    uwb_ibe import sim`` is ``uwb_ibe.sim``; relative ones stay inside the package: '.')."""
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                found.add(".")
            elif node.module == "uwb_ibe":
                found.update(f"uwb_ibe.{a.name}" if a.name in MAPPED else "uwb_ibe" for a in node.names)
            else:
                found.add(node.module)
    return found


def layer(module: str) -> str:
    """The layer (or third-party top-level package) of a dotted module name: ``uwb_ibe.X...`` is X
    for the folders installed under uwb_ibe, the rest of uwb_ibe is uwb_ibe."""
    parts = module.split(".")
    return parts[1] if parts[0] == "uwb_ibe" and len(parts) > 1 and parts[1] in MAPPED else parts[0]


def imported_packages(source: str) -> set:
    """The layers and third-party top-level packages imported anywhere in ``source``."""
    return {m if m == "." else layer(m) for m in imported_modules(source)}


def bare_imports(source: str) -> set:
    """Imports of protocol, sim, onboard or offboard under their folder names, not as uwb_ibe.X."""
    return {m for m in imported_modules(source) if m.split(".")[0] in MAPPED}


def test_the_import_finder_sees_imports_inside_functions():
    src = ("import numpy\ndef f():\n    from uwb_ibe.sim.world import World\n    import uwb_ibe.onboard.runner as r\n"
           "    from uwb_ibe import protocol, api\n    import uwb_ibe.sim_source\n")
    assert imported_packages(src) == {"numpy", "sim", "onboard", "protocol", "uwb_ibe"}
    assert bare_imports(src) == set()
    assert bare_imports("import numpy\ndef f():\n    from sim.world import World\n    import onboard.runner as r\n"
                        "    import protocol\n") == {"sim.world", "onboard.runner", "protocol"}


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


def _tracked(*patterns: str) -> list:
    out = subprocess.run(["git", "ls-files", "-z", *patterns], cwd=ROOT, capture_output=True, text=True)
    if out.returncode != 0:  # pragma: no cover - not a git checkout (an unpacked sdist)
        pytest.skip("not a git checkout")
    return [ROOT / f for f in out.stdout.split("\0") if f and (ROOT / f).is_file()]


def test_nothing_imports_the_folders_under_their_bare_names():
    """Every Python file of the repository (packages, tests, benchmarks, examples, scripts) imports
    uwb_ibe.protocol etc., never protocol etc.: those bare names are other distributions' to claim,
    and from the repository's root (on sys.path) they would load a second copy of each module."""
    bad = [f"{f.relative_to(ROOT)}: {', '.join(sorted(b))}"
           for f in _tracked("*.py") if (b := bare_imports(f.read_text()))]
    assert not bad, "; ".join(bad)


#: an import statement or ``-m`` of a bare folder name in text (code in strings, docs, Docker files)
_BARE_IN_TEXT = re.compile(rf"(?<![\w./-])(?:from ({'|'.join(MAPPED)})(?:\.\w+)* import "
                           rf"|import ({'|'.join(MAPPED)})\.\w|-m ({'|'.join(MAPPED)})\.\w)")


def test_no_text_imports_the_folders_under_their_bare_names():
    """The same for code in strings (``python -c``, subprocesses), docs' snippets and commands, the
    Docker files and scripts."""
    assert _BARE_IN_TEXT.search('python -c "from sim.scenario import load_scenario"')
    assert _BARE_IN_TEXT.search("python -m protocol.docgen README.md")
    assert not _BARE_IN_TEXT.search("python -m uwb_ibe.protocol.docgen protocol/README.md; from uwb_ibe.sim import x")
    bad = []
    for f in _tracked("*.py", "*.md", "*.sh", "*.toml", "*.yaml", "*.yml", "docker/*", ".ci/*"):
        if f.resolve() == Path(__file__).resolve():
            continue  # this file's own examples of what is refused
        try:
            text = f.read_text()
        except UnicodeDecodeError:  # pragma: no cover
            continue
        bad += [f"{f.relative_to(ROOT)}:{n}" for n, line in enumerate(text.splitlines(), 1) if _BARE_IN_TEXT.search(line)]
    assert not bad, "; ".join(bad)


def test_no_bare_folder_module_is_loaded_in_this_process():
    """Whatever ran before in this test process loaded our modules as uwb_ibe.X only."""
    assert not [m for m in sys.modules if m.split(".")[0] in MAPPED]


def test_the_folders_install_under_uwb_ibe_and_nothing_else():
    """pyproject.toml maps each folder to uwb_ibe.<folder> and lists every package (each folder
    below, the scenarios' data folder too), all under uwb_ibe; the shipped scenarios are data."""
    try:
        import tomllib
    except ModuleNotFoundError:  # pragma: no cover
        tomllib = pytest.importorskip("tomli")
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert setuptools["package-dir"] == {"uwb_ibe": "uwb_ibe", **{f"uwb_ibe.{d}": d for d in MAPPED}}
    expected = set()
    for name, folder in setuptools["package-dir"].items():
        for d in [ROOT / folder, *(ROOT / folder).rglob("*")]:
            if d.is_dir() and d.name != "__pycache__" and "__pycache__" not in d.parts:
                expected.add(".".join([name, *d.relative_to(ROOT / folder).parts]))
    assert set(setuptools["packages"]) == expected
    assert all(p == "uwb_ibe" or p.startswith("uwb_ibe.") for p in setuptools["packages"])
    assert setuptools["package-data"] == {"uwb_ibe.sim.scenarios": ["*.toml"]}
    assert sorted(p.name for p in (ROOT / "sim" / "scenarios").glob("*.toml"))


# import name → distribution name, where they differ
_DIST = {"zmq": "pyzmq", "yaml": "pyyaml"}


def test_every_third_party_import_of_the_packages_is_a_declared_dependency():
    """What the runtime packages import is in pyproject's dependencies (tomli with its
    python_version < '3.11' marker: uwb_ibe.sim.scenario falls back to it below 3.11)."""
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
