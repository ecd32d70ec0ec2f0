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


def test_only_the_cli_imports_the_cli():
    """The CLI sits on top: no library module (the daemon's client included) reaches up into it."""
    offenders = [
        (mod, sorted(n for n in names if n.startswith("mpitof.cli")))
        for mod, names in modules()
        if not mod.startswith("mpitof/cli/")
        and mod != "mpitof/__main__.py"
        and any(n.startswith("mpitof.cli") for n in names)
    ]
    assert offenders == []


def test_runtime_never_imports_tests():
    offenders = [mod for mod, names in modules() if any(top(n) in {"tests", "conftest", "pytest"} for n in names)]
    assert offenders == []


# -- no import cycles ------------------------------------------------------------------


def module_files() -> dict[str, tuple[Path, bool]]:
    """Every module of the package by dotted name: (its file, whether it is a package)."""
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        is_package = parts[-1] == "__init__"
        if is_package:
            parts.pop()
        found[".".join(parts)] = (path, is_package)
    return found


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _import_nodes(tree: ast.AST) -> list[ast.Import | ast.ImportFrom]:
    """Every import statement, at any depth, except the body of ``if TYPE_CHECKING:``."""
    found: list[ast.Import | ast.ImportFrom] = []
    pending: list[ast.AST] = [tree]
    while pending:
        node = pending.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            found.append(node)
        if isinstance(node, ast.If) and _is_type_checking(node):
            pending.extend(node.orelse)
            continue
        pending.extend(ast.iter_child_nodes(node))
    return found


def import_graph() -> dict[str, set[str]]:
    """Module -> the modules of the package it imports (top-level and function-level).

    ``from pkg import name`` is an edge to ``pkg.name`` when that is a module, else to
    ``pkg``; relative imports are resolved against the importing module's package.
    """
    files = module_files()
    graph: dict[str, set[str]] = {}
    for name, (path, is_package) in files.items():
        package = name if is_package else name.rpartition(".")[0]
        targets: set[str] = set()
        for node in _import_nodes(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                targets.update(alias.name for alias in node.names if alias.name in files)
                continue
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            for alias in node.names:
                if f"{source}.{alias.name}" in files:
                    targets.add(f"{source}.{alias.name}")
                elif source in files:
                    targets.add(source)
        targets.discard(name)
        graph[name] = targets
    return graph


def reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    seen: set[str] = set()
    pending = [start]
    while pending:
        for target in graph[pending.pop()]:
            if target not in seen:
                seen.add(target)
                pending.append(target)
    return seen


def cycles(graph: dict[str, set[str]], limit: int = 100) -> list[list[str]]:
    """The elementary cycles of ``graph`` (at most ``limit``), each as ``[a, b, ..., a]``
    starting at its smallest name, so that each one is listed once."""
    reach = {node: reachable(graph, node) for node in graph}
    found: list[list[str]] = []
    for start in sorted(graph):
        # Only the modules on some cycle through start: reachable both ways.
        between = {node for node in reach[start] if start in reach[node] and node > start}
        _walk(graph, between, [start], found, limit)
    return found


def _walk(graph: dict[str, set[str]], between: set[str], path: list[str], found: list[list[str]], limit: int) -> None:
    """Extend ``path`` by every module of ``between`` not on it; record each way back to its start."""
    for target in sorted(graph[path[-1]]):
        if len(found) >= limit:
            return
        if target == path[0]:
            found.append([*path, target])
        elif target in between and target not in path:
            _walk(graph, between, [*path, target], found, limit)


def test_cycle_finder_lists_each_cycle_once():
    graph = {"a": {"b"}, "b": {"a", "c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(graph) == [["a", "b", "a"], ["a", "b", "c", "a"]]


def test_import_graph_resolves_relative_and_from_package_imports():
    graph = import_graph()
    assert "mpitof.emulator.board" in graph["mpitof.emulator"]  # from mpitof.emulator.board import Board
    assert "mpitof.emulator.scene" in graph["mpitof.emulator.sensor"]
    assert "mpitof.emulator.sensor" in graph["mpitof.emulator"]  # a function-level import
    assert "mpitof.driver.transports.base" in graph["mpitof.driver.transports.serial_port"]


def test_no_import_cycles_inside_the_package():
    """No module of ``mpitof`` imports, directly or through others, a module that
    imports it back: each pair of modules has one direction.

    Every import counts, at module level or inside a function (a function-level
    import only defers a cycle, it does not remove it); only the body of ``if
    TYPE_CHECKING:`` is skipped, as it never runs.  An import names the module it
    executes: ``from pkg import mod`` is an edge to ``pkg.mod`` when that is a
    module, otherwise to ``pkg`` (its ``__init__``).  Importing ``pkg.mod`` also runs
    ``pkg/__init__.py`` first, but that implicit step is not an edge: a package's
    ``__init__`` that re-exports its submodules is then no cycle with them, while a
    submodule that imports a name from an ``__init__`` which imports it back is one.  A
    package's lazy ``__getattr__`` (``importlib.import_module`` of a string) is not an
    import statement and is not counted.
    """
    found = cycles(import_graph())
    assert not found, "import cycles:\n" + "\n".join(" -> ".join(cycle) for cycle in found)
