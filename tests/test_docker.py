"""docker/: the image and the two-service demo, checked without a Docker engine.

What needs an engine (building the image, running the services) is not checked here; these tests
hold the files to the repository: the compose commands are real `uwb-ibe` command lines (parsed
by the click app itself, so a renamed option or a removed framework fails here), the paths they
name exist, the vehicle reaches the server the compose file starts, and the Dockerfile copies
what the package needs and enters through the console script.
"""
from __future__ import annotations

import importlib
import json
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import urlparse

import click
import pytest
from click.testing import CliRunner

try:
    import tomllib
except ImportError:  # Python 3.10
    tomllib = pytest.importorskip("tomli")

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
DOCKERFILE = DOCKER / "Dockerfile"
COMPOSE = DOCKER / "compose.yaml"
DOCKERIGNORE = ROOT / ".dockerignore"
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
EXE = str(Path(sys.executable).parent / "uwb-ibe")


# ---------------------------------------------------------------- helpers


def dockerfile_instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) in order: comments and blank lines dropped, continuations joined."""
    out, buf = [], ""
    for line in text.splitlines():
        s = line.strip()
        if not s or s.startswith("#"):  # Docker drops comment lines inside a continuation too
            continue
        if s.endswith("\\"):
            buf += s[:-1] + " "
            continue
        instr, _, args = (buf + s).partition(" ")
        out.append((instr.upper(), args.strip()))
        buf = ""
    assert not buf, "Dockerfile ends inside a line continuation"
    return out


def exec_form(args: str) -> list[str]:
    assert args.startswith("["), f"not the exec (JSON) form: {args}"
    value = json.loads(args)
    assert isinstance(value, list) and all(isinstance(v, str) for v in value)
    return value


def instructions(name: str) -> list[str]:
    return [a for i, a in dockerfile_instructions(DOCKERFILE.read_text()) if i == name]


def copy_sources() -> list[str]:
    """The context paths of every COPY/ADD (flags dropped), as written."""
    sources = []
    for instr, args in dockerfile_instructions(DOCKERFILE.read_text()):
        if instr not in ("COPY", "ADD"):
            continue
        words = exec_form(args) if args.startswith("[") else shlex.split(args)
        flags = [w for w in words if w.startswith("--")]
        assert not any(f.startswith("--from") for f in flags), "COPY --from: not a context path"
        paths = [w for w in words if not w.startswith("--")]
        assert len(paths) >= 2, f"{instr} {args}"
        sources += paths[:-1]
    return sources


def dockerignore_patterns() -> list[str]:
    lines = [ln.strip() for ln in DOCKERIGNORE.read_text().splitlines()]
    return [ln for ln in lines if ln and not ln.startswith("#")]


def _dockerignore_regex(pattern: str) -> re.Pattern:
    """A .dockerignore pattern as a regex: `*` and `?` stay within a path element, `**` spans any."""
    out, i = "", 0
    while i < len(pattern):
        if pattern.startswith("**/", i):
            out, i = out + "(?:.*/)?", i + 3
        elif pattern.startswith("**", i):
            out, i = out + ".*", i + 2
        elif pattern[i] == "*":
            out, i = out + "[^/]*", i + 1
        elif pattern[i] == "?":
            out, i = out + "[^/]", i + 1
        elif pattern[i] == "[":
            j = pattern.index("]", i)
            out, i = out + pattern[i:j + 1], j + 1
        else:
            out, i = out + re.escape(pattern[i]), i + 1
    return re.compile(out + r"\Z")


def dockerignored(rel: str) -> bool:
    """Whether .dockerignore leaves `rel` (a path relative to the context) out of the context.

    Docker's rules, closely enough for these files: the last matching pattern wins, `!` re-includes,
    and a pattern that matches a folder leaves out everything under it.
    """
    parts = Path(rel).parts
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    excluded = False
    for pat in dockerignore_patterns():
        negate = pat.startswith("!")
        rx = _dockerignore_regex(pat.lstrip("!").strip().strip("/"))
        if any(rx.match(p) for p in prefixes):
            excluded = not negate
    return excluded


def console_script() -> tuple[str, str]:
    (name, target), = PYPROJECT["project"]["scripts"].items()
    return name, target


def cli_app() -> click.Command:
    module, attr = console_script()[1].split(":")
    return getattr(importlib.import_module(module), attr)


def parse_cli(args: list[str]) -> click.Context:
    """Parse a `uwb-ibe` command line the way the console script would, without running it.

    Descends through the groups by subcommand name and lets the leaf command parse and convert its
    options (unknown options, bad choices and bad numbers raise click's usage errors).
    """
    cmd, rest, path = cli_app(), list(args), [console_script()[0]]
    while isinstance(cmd, click.Group):
        assert rest, f"{' '.join(path)} needs a subcommand"
        name, rest = rest[0], rest[1:]
        sub = cmd.get_command(click.Context(cmd, info_name=path[-1]), name)
        assert sub is not None, f"{' '.join(path)} has no subcommand {name!r}"
        cmd, path = sub, path + [name]
    known = {opt for p in cmd.params for opt in (*p.opts, *p.secondary_opts)}
    for word in rest:
        if word.startswith("--"):
            assert word.split("=", 1)[0] in known, f"{' '.join(path)} has no option {word}"
    ctx = cmd.make_context(" ".join(path), rest)
    ctx.path = path  # type: ignore[attr-defined]
    return ctx


def command_words(service: dict) -> list[str]:
    cmd = service["command"]
    return shlex.split(cmd) if isinstance(cmd, str) else [str(w) for w in cmd]


def endpoint(url: str) -> tuple[str, int]:
    u = urlparse(url)
    assert u.scheme == "tcp" and u.hostname and u.port, url
    return u.hostname, u.port


@pytest.fixture(scope="module")
def compose() -> dict:
    yaml = pytest.importorskip("yaml")
    doc = yaml.safe_load(COMPOSE.read_text())
    assert isinstance(doc, dict) and isinstance(doc.get("services"), dict)
    return doc


@pytest.fixture(scope="module")
def services(compose) -> dict:
    return compose["services"]


# ---------------------------------------------------------------- Dockerfile


def test_base_image_satisfies_requires_python():
    (base,) = instructions("FROM")
    assert base == "python:3.11-slim"
    tag = tuple(int(x) for x in re.match(r"python:(\d+)\.(\d+)", base).groups())
    need = tuple(int(x) for x in re.search(r">=\s*(\d+)\.(\d+)", PYPROJECT["project"]["requires-python"]).groups())
    assert tag >= need


def test_entrypoint_is_the_console_script_and_default_cmd_runs():
    (entry,) = instructions("ENTRYPOINT")
    assert exec_form(entry) == [console_script()[0]]
    (cmd,) = instructions("CMD")
    res = CliRunner().invoke(cli_app(), exec_form(cmd))
    assert res.exit_code == 0, res.output


def test_runs_as_unprivileged_user_with_a_workdir():
    users = instructions("USER")
    assert users and users[-1].split(":")[0] not in ("root", "0")
    names = [i for i, _ in dockerfile_instructions(DOCKERFILE.read_text())]
    assert "WORKDIR" in names
    assert names.index("USER") < max(k for k, n in enumerate(names) if n == "WORKDIR"), \
        "the last WORKDIR should come after USER (a folder of the service user)"


def test_copy_sources_exist_and_cover_the_package():
    sources = copy_sources()
    for src in sources:
        assert not Path(src).is_absolute() and ".." not in Path(src).parts, src
        assert (ROOT / src).exists(), f"COPY source {src} is not in the repository"
    copied = {Path(s).parts[0] for s in sources}
    # What `pip install .` needs: the project file, the constraints, the readme pyproject names...
    assert {"pyproject.toml", "constraints.txt", PYPROJECT["project"]["readme"]} <= copied
    # ...and every folder pyproject's package-dir installs (a new package must be copied too).
    packages = {Path(d).parts[0] for d in PYPROJECT["tool"]["setuptools"]["package-dir"].values()}
    assert packages == {"protocol", "sim", "onboard", "offboard", "uwb_ibe"}
    assert packages <= copied, f"not copied: {sorted(packages - copied)}"
    assert not copied & {"tests", "benchmarks", ".venv", ".git", "."}


def test_install_is_pinned_non_editable_from_the_default_index():
    runs = [r for r in instructions("RUN") if "pip install" in r]
    assert runs
    for run in runs:
        assert "-c constraints.txt" in run, run
        assert not re.search(r"(^|\s)(-e|--editable)\s", run), run
        assert not re.search(r"(^|\s)(-i|--index-url|--extra-index-url)[\s=]", run), run
        assert "[test]" not in run
    assert "constraints.txt" in copy_sources() or any("constraints.txt" in s for s in instructions("COPY"))
    assert any(re.search(r"pip install -c constraints.txt \.(\s|$)", r) for r in runs), "the package itself"


@pytest.mark.skipif(sys.version_info < (3, 11), reason="the image's Python has tomllib; this one has not")
def test_dependency_layer_lists_the_project_dependencies():
    """The first pip install reads the dependencies out of pyproject.toml with this very code."""
    run = next(r for r in instructions("RUN") if "tomllib" in r)
    code = re.search(r'python -c "(.*?)" >', run).group(1)
    assert not re.search(r'[$`"]|\\[^n]', code), "the shell would rewrite this code"
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert res.stdout.splitlines() == PYPROJECT["project"]["dependencies"]  # one requirement a line


def test_exposes_the_server_port(services):
    bind = parse_cli(command_words(services["offboard"])).params["bind"]
    (expose,) = instructions("EXPOSE")
    assert str(endpoint(bind)[1]) in expose.replace("/tcp", "").split()


# ---------------------------------------------------------------- compose.yaml


def test_both_services_build_this_image(services):
    assert {"offboard", "onboard"} <= set(services)
    for name in ("offboard", "onboard"):
        build = services[name]["build"]
        context = (COMPOSE.parent / build["context"]).resolve()
        assert context == ROOT, f"{name}: build context {context}"
        assert (context / build["dockerfile"]).resolve() == DOCKERFILE.resolve()
        assert (context / ".dockerignore").is_file()


@pytest.mark.parametrize("name", ["offboard", "onboard"])
def test_commands_are_real_cli_command_lines(services, name):
    words = command_words(services[name])
    ctx = parse_cli(words)
    assert ctx.path[1:] == {"offboard": ["offboard", "serve"], "onboard": ["onboard", "fly"]}[name]
    res = CliRunner().invoke(cli_app(), ctx.path[1:] + ["--help"])
    assert res.exit_code == 0, res.output


def test_vehicle_reaches_the_server_of_this_compose_file(services):
    from uwb_ibe.protocol.frameworks import OFFBOARD, framework_names
    SERVER_FRAMEWORKS = framework_names(OFFBOARD)

    server = parse_cli(command_words(services["offboard"])).params
    fly = parse_cli(command_words(services["onboard"])).params
    bind_host, bind_port = endpoint(server["bind"])
    host, port = endpoint(fly["server"])
    assert bind_host in ("0.0.0.0", "*", "::"), "a loopback bind is unreachable from the other container"
    assert host == "offboard" and host in services
    assert port == bind_port
    assert fly["framework"] in SERVER_FRAMEWORKS, "the demo's vehicle should learn from the server"
    deps = services["onboard"]["depends_on"]
    assert "offboard" in deps
    if isinstance(deps, dict) and deps["offboard"].get("condition") == "service_healthy":
        assert "healthcheck" in services["offboard"]


def test_metrics_land_in_a_bind_mount_outside_the_build_context(services):
    out = Path(str(parse_cli(command_words(services["onboard"])).params["out"]))
    mounts = [v.split(":")[:2] for v in services["onboard"]["volumes"]]
    hits = [(host, target) for host, target in mounts if out == Path(target) or Path(target) in out.parents]
    assert hits, f"--out {out} is not inside a mounted volume"
    host, _ = hits[0]
    assert host.startswith("."), "a bind mount relative to the compose file"
    rel = (COMPOSE.parent / host).resolve().relative_to(ROOT)
    assert dockerignored(str(rel)), f"{rel} would be sent with the build context"


def test_services_share_a_private_network_and_publish_no_port(compose, services):
    nets = [set(services[n].get("networks") or []) for n in ("offboard", "onboard")]
    shared = nets[0] & nets[1]
    assert shared and shared <= set(compose.get("networks") or {})
    for name, svc in services.items():
        assert "ports" not in svc, f"{name} publishes a port: the server is for the compose network only"
        assert svc.get("network_mode") is None


@pytest.mark.slow
def test_healthcheck_probe_tells_a_listening_server_from_none(services):
    """Runs the compose file's health check here, against a real `uwb-ibe offboard serve`."""
    test = services["offboard"]["healthcheck"]["test"]
    assert test[0] == "CMD" and test[1] == "python" and test[2] == "-c"
    code = test[3]
    bind_port = endpoint(parse_cli(command_words(services["offboard"])).params["bind"])[1]
    assert str(bind_port) in code

    proc = subprocess.Popen([EXE, "offboard", "serve", "--bind", "tcp://127.0.0.1:*"], stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()
        assert line.startswith("listening on "), line
        port = endpoint(line.split("listening on ", 1)[1].strip())[1]
        probe = [sys.executable, "-c", code.replace(str(bind_port), str(port))]
        for _ in range(3):
            assert subprocess.run(probe, capture_output=True, timeout=30).returncode == 0
        time.sleep(0.2)
        assert proc.poll() is None, "the probes upset the server"
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=15)
    assert proc.returncode == 0 and "0 errors" in err, err
    assert subprocess.run(probe, capture_output=True, timeout=30).returncode != 0, "healthy with no server"


# ---------------------------------------------------------------- .dockerignore and hosts


def test_dockerignore_keeps_environments_and_outputs_out_but_not_the_sources():
    for path in (".venv", ".git", "sim/__pycache__", "sim/__pycache__/world.cpython-311.pyc",
                 "uwb_ibe.egg-info", ".pytest_cache", "out", "docker/out/ribe/metrics.json", "demo-out"):
        assert dockerignored(path), path
    for src in copy_sources():
        top = ROOT / src
        files = [top] if top.is_file() else [f for f in top.rglob("*") if f.is_file()]
        for f in files:
            rel = f.relative_to(ROOT)
            if "__pycache__" in rel.parts or f.suffix == ".pyc":
                continue
            assert not dockerignored(str(rel)), f"{rel} is copied but .dockerignore leaves it out"


def test_no_network_host_is_named():
    """Only PyPI, pip's default, is reached; no other host or address is written into these files."""
    for f in (DOCKERFILE, COMPOSE, DOCKER / "README.md", DOCKERIGNORE):
        text = f.read_text()
        urls = [u for u in re.findall(r"\b[a-z][a-z0-9+.-]*://[^\s'\")>]+", text) if not u.startswith("tcp://")]
        assert not urls, f"{f.name}: {urls}"
        hosts = re.findall(r"\b[a-z0-9-]+(?:\.[a-z0-9-]+)*\.(?:org|com|io|net|dev|ai|co)\b", text, re.I)
        assert not hosts, f"{f.name}: {hosts}"
