"""Packaging: what each extra brings, and the files generated from pyproject.toml.

The CLI runs in real subprocesses with the optional libraries blocked (a prelude
sets ``sys.modules[name] = None`` before ``mpitof.cli.main.main`` runs, so that
importing them fails as if they were not installed).  Base commands must work
that way; a command that needs a missing extra says which, in one line, with its
own exit code.
"""

from __future__ import annotations

import importlib.util
import json
import re
import selectors
import signal
import socket
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from clihelp import REPO, cli_env
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

from mpitof import extras
from mpitof.cli import exitcodes
from mpitof.cli.main import COMMANDS

#: Every module an extra brings; none may be imported by the base commands.
OPTIONAL = tuple(module for modules in extras.EXTRAS.values() for module in modules)
#: A 40 x 30 emulated sensor keeps the captures and solves quick.
SMALL = "emulator://paper?seed=1&width=40&height=30"
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))

#: ``python -c PRELUDE BLOCKED [UNGUARDED] ARGS...``: the mpitof command with the
#: comma-separated modules BLOCKED made unimportable.  With UNGUARDED=1,
#: ``extras.needs`` guards nothing, as for an import site that does not use it.
PRELUDE = """\
import contextlib, sys
for name in sys.argv.pop(1).split(","):
    if name:
        sys.modules[name] = None
if sys.argv.pop(1) == "1":
    import mpitof.extras
    mpitof.extras.needs = lambda extra, feature: contextlib.nullcontext()
sys.argv[0] = "mpitof"
from mpitof.cli.main import main
sys.exit(main())
"""


def without(
    *args: str, cwd: Path, blocked: tuple[str, ...] = OPTIONAL, unguarded: bool = False, timeout: float = 240
) -> subprocess.CompletedProcess:
    """Run ``mpitof ARGS`` with the ``blocked`` modules unimportable."""
    return subprocess.run(
        [sys.executable, "-c", PRELUDE, ",".join(blocked), "1" if unguarded else "0", *args],
        cwd=cwd,
        env=cli_env(XDG_CONFIG_HOME=str(cwd / "xdg")),
        capture_output=True,
        text=True,
        timeout=timeout,
        stdin=subprocess.DEVNULL,
    )


def load_tool(name: str):
    spec = importlib.util.spec_from_file_location(name, REPO / "tools" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def requirements(*groups: str) -> list[Requirement]:
    """The requirements of pyproject's base (``"base"``) and of the named extras."""
    project = PYPROJECT["project"]
    found = []
    for group in groups:
        found += project["dependencies"] if group == "base" else project["optional-dependencies"][group]
    return [Requirement(text) for text in found]


# --- the message of a missing extra -------------------------------------------------


def missing(command: str, module: str, extra: str) -> str:
    return f"mpitof {command} needs {module}, which is not installed: pip install 'mpitof[{extra}]'"


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (("plot", "sweep.h5"), missing("plot", "matplotlib", "plot")),
        (("demo", "paper", "-o", "demo"), missing("demo", "matplotlib", "plot")),
        (("daemon",), missing("daemon", "uvicorn", "daemon")),
        (("status",), missing("status", "httpx", "daemon")),
        (("queue", "--pause"), missing("queue", "httpx", "daemon")),
    ],
    ids=["plot", "demo", "daemon", "status", "queue"],
)
def test_a_command_whose_extra_is_missing_says_which_to_install_in_one_line(tmp_path, args, expected):
    result = without(*args, cwd=tmp_path)
    assert result.returncode == exitcodes.MISSING_EXTRA, result.stderr
    assert result.stderr.splitlines() == [expected], result.stderr
    assert result.stdout == ""
    assert not (tmp_path / "demo").exists()  # the demo says so before capturing


@pytest.mark.parametrize(
    "module",
    # fastapi in the subset; the others take the same path (one subprocess each)
    ["fastapi", pytest.param("starlette", marks=pytest.mark.slow), pytest.param("prometheus_client", marks=pytest.mark.slow)],
)
def test_each_missing_module_of_the_daemon_extra_is_named(tmp_path, module):
    result = without("daemon", cwd=tmp_path, blocked=(module,))
    assert result.stderr.splitlines() == [missing("daemon", module, "daemon")], result.stderr
    assert result.returncode == exitcodes.MISSING_EXTRA


def test_capture_through_a_running_daemon_needs_the_daemon_extra(tmp_path):
    # A socket where the configured daemon listens: capture would submit the sweep to it.
    sockets = tmp_path / "run"
    sockets.mkdir()
    config = tmp_path / "config.toml"
    config.write_text(f'[daemon]\nsocket_directory = "{sockets}"\n', encoding="utf-8")
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as listener:
        listener.bind(str(sockets / "mpitof.sock"))
        listener.listen()
        result = without("capture", "-f", "3", "--config", str(config), cwd=tmp_path)
    assert result.stderr.splitlines() == [missing("capture", "httpx", "daemon")], result.stderr
    assert result.returncode == exitcodes.MISSING_EXTRA
    assert not (tmp_path / "captures").exists()


def test_an_optional_import_outside_the_guard_still_gives_the_one_line(tmp_path):
    result = without("plot", "sweep.h5", cwd=tmp_path, unguarded=True)
    assert result.stderr.splitlines() == [missing("plot", "matplotlib", "plot")], result.stderr
    assert result.returncode == exitcodes.MISSING_EXTRA


def test_debug_shows_the_traceback_of_a_missing_extra(tmp_path):
    result = without("plot", "sweep.h5", "--debug", cwd=tmp_path)
    assert "Traceback" in result.stderr
    assert "MissingExtra: mpitof.plots needs matplotlib" in result.stderr


def test_missing_extra_is_an_import_error_of_the_error_tree():
    from mpitof.errors import MpitofError

    error = extras.MissingExtra("mpitof.plots", "matplotlib", "plot")
    assert isinstance(error, MpitofError) and isinstance(error, ImportError)
    assert error.name == "matplotlib"
    assert str(error) == "mpitof.plots needs matplotlib, which is not installed: pip install 'mpitof[plot]'"


def test_needs_passes_other_missing_modules_through():
    with pytest.raises(ModuleNotFoundError) as caught, extras.needs("plot", "here"):
        import mpitof_no_such_module  # noqa: F401
    assert type(caught.value) is ModuleNotFoundError
    with pytest.raises(ModuleNotFoundError), extras.needs("plot", "here"):  # another extra's module
        raise ModuleNotFoundError("no httpx", name="httpx")


# --- the base commands without any extra --------------------------------------------


@pytest.mark.slow  # one subprocess per command; the top-level --help runs in the subset (below)
def test_help_of_every_command_works_without_extras(tmp_path):
    top = without("--help", cwd=tmp_path)
    assert top.returncode == 0, top.stderr
    for command in COMMANDS:
        assert command in top.stdout
        result = without(command, "--help", cwd=tmp_path)
        assert result.returncode == 0, (command, result.stderr)
        assert result.stdout.startswith(f"usage: mpitof {command}"), (command, result.stdout)


def test_base_commands_work_without_extras(tmp_path):
    info = without("info", "--device", SMALL, "--json", cwd=tmp_path)
    assert info.returncode == 0, info.stderr
    assert json.loads(info.stdout)["width"] == 40

    capture = without("capture", "-f", "7", "-t", "1ms", "--device", SMALL, "-o", "sweep.h5", "-q", cwd=tmp_path)
    assert capture.returncode == 0, capture.stderr
    assert (tmp_path / "sweep.h5").is_file()

    inspect = without("inspect", "sweep.h5", cwd=tmp_path)
    assert inspect.returncode == 0, inspect.stderr
    assert "complete" in inspect.stdout

    solve = without("solve", "sweep.h5", "-k", "2", cwd=tmp_path)
    assert solve.returncode == 0, solve.stderr

    calibrate = without(
        "calibrate", "--distance", "2.0", "-f", "7", "--device", "emulator://flat?width=40&height=30", "-o", "cal.h5",
        cwd=tmp_path,
    )
    assert calibrate.returncode == 0, calibrate.stderr
    assert (tmp_path / "cal.h5").is_file()


def test_emulate_works_without_extras(tmp_path):
    process = subprocess.Popen(
        [sys.executable, "-c", PRELUDE, ",".join(OPTIONAL), "0", "emulate", "--tcp", "0", "--seed", "1"],
        cwd=tmp_path,
        env=cli_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        stdin=subprocess.DEVNULL,
    )
    try:
        with selectors.DefaultSelector() as selector:
            selector.register(process.stdout, selectors.EVENT_READ)
            assert selector.select(60), "no address printed"
        url = process.stdout.readline().strip()
        assert url.startswith("socket://127.0.0.1:"), (url, process.stderr.read() if not url else "")
        info = without("info", "--device", url, "--json", cwd=tmp_path)
        assert info.returncode == 0, info.stderr
    finally:
        process.send_signal(signal.SIGTERM)
        stderr = process.communicate(timeout=30)[1]
    assert process.returncode == 0, stderr


#: Lists the optional modules loaded after ``import mpitof`` and after ``mpitof --help``.
IMPORTS_PROBE = """\
import contextlib, io, json, sys
optional = sys.argv[1].split(",")
def loaded():
    return sorted(m for m in sys.modules if m.partition(".")[0] in optional)
import mpitof
after_import = loaded()
from mpitof.cli.main import main
with contextlib.redirect_stdout(io.StringIO()):
    try:
        main(["--help"])
    except SystemExit:
        pass
print(json.dumps({"import mpitof": after_import, "mpitof --help": loaded()}))
"""


def test_import_mpitof_and_help_load_no_optional_module(tmp_path):
    result = subprocess.run(
        [sys.executable, "-c", IMPORTS_PROBE, ",".join(OPTIONAL)],
        cwd=tmp_path,
        env=cli_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout) == {"import mpitof": [], "mpitof --help": []}


# --- pyproject.toml and the files generated from it ---------------------------------


def test_the_extras_of_pyproject_are_those_mpitof_extras_knows():
    optional = PYPROJECT["project"]["optional-dependencies"]
    for extra, modules in extras.EXTRAS.items():
        names = {canonicalize_name(r.name) for r in requirements(extra)}
        # starlette comes with fastapi, distributed with dask[distributed]; every other
        # module is its own distribution.
        assert names == {canonicalize_name(m) for m in modules if m not in ("starlette", "distributed")}, extra
    assert {r.name for r in requirements("test") if r.name == "mpitof"} == {"mpitof"}
    assert Requirement(optional["test"][0]).extras == {"plot", "daemon", "cluster", "export", "bluesky"}
    base = {canonicalize_name(r.name) for r in requirements("base")}
    assert not base & {canonicalize_name(m) for m in OPTIONAL}


def test_every_dependency_has_a_lower_bound():
    for requirement in requirements("base", "plot", "daemon", "cluster", "export", "bluesky", "test"):
        if requirement.name != "mpitof":
            assert any(spec.operator == ">=" for spec in requirement.specifier), requirement


def test_the_lower_bounds_file_is_up_to_date():
    tool = load_tool("lower_bounds")
    text = (REPO / "constraints" / "lower-bounds.txt").read_text(encoding="utf-8")
    assert text == tool.render(tool.lower_bounds(PYPROJECT)), "run: python tools/lower_bounds.py"
    pins = dict(line.split("==") for line in text.splitlines() if "==" in line and not line.startswith("#"))
    for requirement in requirements("base", "plot", "daemon", "cluster", "export", "bluesky", "test"):
        if requirement.name == "mpitof":
            continue
        bound = next(spec.version for spec in requirement.specifier if spec.operator == ">=")
        assert Version(pins[canonicalize_name(requirement.name)]) == Version(bound), requirement


def read_pins(path: Path) -> dict[str, Version]:
    pins = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            match = re.fullmatch(r"([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;]+)", line)
            assert match, f"{path.name}: not an exact pin: {line!r}"
            pins[canonicalize_name(match.group(1))] = Version(match.group(2))
    return pins


def test_the_daemon_deployment_pins_satisfy_pyproject_and_cover_the_daemon_role():
    pins = read_pins(REPO / "deploy" / "daemon-requirements.txt")
    for requirement in requirements("base", "daemon"):
        name = canonicalize_name(requirement.name)
        assert name in pins, f"deploy/daemon-requirements.txt lacks {name}: regenerate it"
        assert requirement.specifier.contains(pins[name], prereleases=True), (requirement, pins[name])
    # The lab daemon's role: no plotting stack, no test tools, not mpitof itself.
    for name in ("matplotlib", "pytest", "mpitof"):
        assert name not in pins
