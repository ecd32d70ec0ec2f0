"""Scene overrides given as text, and the messages of a scene that fails validation.

A scene file's fields can be overridden by ``KEY=VALUE`` text, as it arrives in an
``emulator://`` URL's query (see :meth:`mpitof.emulator.scene.Scene.load`).
:func:`set_path` writes one such value at its dotted path into the raw scene data
before validation; :func:`describe` turns a failed validation into one message that
names every bad field, and the override that put it there.  Neither knows the
scene model: :mod:`mpitof.emulator.scene` passes in its field names.
"""

from __future__ import annotations

from collections.abc import Collection
from typing import Any

from pydantic import ValidationError

from mpitof.errors import ConfigError


def set_path(
    data: dict[str, Any],
    path: tuple[str, ...],
    value: str,
    *,
    key: str,
    source: str,
    aliases: dict[str, Any],
    fields: Collection[str],
) -> None:
    """Set ``value`` at the dotted ``path`` in the raw scene ``data``.

    ``key`` is the override as the user gave it, ``aliases`` the scene's
    ``[parameters]`` table and ``fields`` the scene's top-level field names.

    Raises
    ------
    ConfigError
        If the path names no field of the scene (the message lists the scene's
        parameters).
    """

    def unknown(why: str) -> ConfigError:
        names = ", ".join(sorted(aliases)) or "(none)"
        return ConfigError(
            f"{source}: unknown override key {key!r} ({why}); this scene's parameters: "
            f"{names}; any field can also be named by its dotted path, e.g. layers.0.depth_m"
        )

    if not path or any(not part for part in path):
        raise unknown("empty path segment")
    if path[0] not in fields or path[0] == "parameters":
        raise unknown(f"{path[0]!r} is not a scene field")
    node: Any = data
    for depth, part in enumerate(path):
        last = depth == len(path) - 1
        if isinstance(node, list):
            if not (part.isascii() and part.isdigit()) or int(part) >= len(node):
                raise unknown(f"no element {part!r} in {'.'.join(path[:depth])}")
            if last:
                node[int(part)] = value
            else:
                node = node[int(part)]
        elif isinstance(node, dict):
            if last:
                node[part] = value
            else:
                node = node.setdefault(part, {})
        else:
            raise unknown(f"{'.'.join(path[:depth])} has no fields")


def describe(
    exc: ValidationError,
    source: str,
    override_paths: dict[tuple[str, ...], str],
    data: dict[str, Any],
) -> str:
    """One message naming every bad field of a failed scene validation."""
    problems = []
    for error in exc.errors():
        loc = tuple(str(part) for part in error["loc"])
        # Union members add their type name to the location; drop those parts.
        loc = tuple(part for part in loc if not _is_union_tag(part))
        field = ".".join(loc) or "(top level)"
        if error["type"] == "extra_forbidden" and loc in override_paths:
            problems.append(f"unknown override key {override_paths[loc]!r} (no field {field})")
            continue
        where = f"field {field!r}"
        if loc in override_paths:
            where += f" (override {override_paths[loc]!r})"
        message = error["msg"]
        if error["type"] == "missing":
            message = "required field is missing"
        elif error["type"] == "extra_forbidden":
            message = "unknown field"
        else:
            message += f" (got {error['input']!r})"
        problems.append(f"{where}: {message}")
    name = data.get("name") if isinstance(data, dict) else None
    label = f" (scene {name!r})" if isinstance(name, str) else ""
    return f"{source}{label}: " + "; ".join(problems)


def _is_union_tag(part: str) -> bool:
    return part in {"Region", "function-after[_check_order(), Region]"} or part.startswith(
        ("literal[", "function-")
    )
