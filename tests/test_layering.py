"""The import rules of docs/architecture.md, checked on the source."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "mpitof"

#: The only modules that may import pyserial or pyusb.
IO_MODULES = {
    "mpitof/driver/transports/serial_port.py",
    "mpitof/driver/transports/usb_bulk.py",
    "mpitof/emulator/usb_backend.py",
}


def imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        if "data" in path.relative_to(PACKAGE).parts:
            continue
        yield path.relative_to(PACKAGE.parent).as_posix(), imports(path)


def top(name: str) -> str:
    return name.split(".")[0]


def test_only_transport_modules_import_serial_or_usb():
    offenders = [
        (mod, sorted(n for n in names if top(n) in {"serial", "usb"}))
        for mod, names in modules()
        if mod not in IO_MODULES and any(top(n) in {"serial", "usb"} for n in names)
    ]
    assert offenders == []


def test_solver_imports_neither_driver_nor_emulator():
    offenders = [
        (mod, sorted(names))
        for mod, names in modules()
        if mod.startswith("mpitof/solver/")
        and any(n.startswith(("mpitof.driver", "mpitof.emulator", "mpitof.capture")) for n in names)
    ]
    assert offenders == []


def test_protocol_does_no_io():
    for mod, names in modules():
        if mod.startswith("mpitof/protocol"):
            assert not {top(n) for n in names} & {"serial", "usb", "socket", "os", "threading", "h5py"}, mod


def test_runtime_never_imports_tests():
    offenders = [mod for mod, names in modules() if any(top(n) in {"tests", "conftest", "pytest"} for n in names)]
    assert offenders == []
