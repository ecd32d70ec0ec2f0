"""Building the effective configuration from files, the environment and flags.

Owns the search for a config file, reading TOML, the ``MPITOF_*`` environment
variables, merging the layers in order of precedence (see :mod:`mpitof.config`) and
turning pydantic's validation errors into one-line :class:`~mpitof.errors.ConfigError`
messages.
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from mpitof.config.models import Config
from mpitof.config.parsing import parse_integration_time
from mpitof.errors import ConfigError

ENV_PREFIX = "MPITOF_"


def config_search_path() -> list[Path]:
    """The files tried, in order, when neither ``--config`` nor ``$MPITOF_CONFIG`` is set."""
    xdg = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return [Path("mpitof.toml"), Path(xdg) / "mpitof" / "config.toml", Path("/etc/mpitof/config.toml")]


def find_config_file(
    explicit: str | os.PathLike | None = None, environ: dict[str, str] | None = None
) -> Path | None:
    """Return the config file to load, or None when there is none.

    An explicit path (``--config``) or ``$MPITOF_CONFIG`` must exist.
    """
    env = os.environ if environ is None else environ
    for origin, value in (("--config", explicit), ("MPITOF_CONFIG", env.get("MPITOF_CONFIG"))):
        if value is not None and not str(value).strip():
            raise ConfigError(f"{origin} is empty; give the path of a config file")
        if value:
            path = Path(value)
            if not path.is_file():
                raise ConfigError(f"{path}: config file not found (from {origin})")
            return path
    for path in config_search_path():
        if path.is_file():
            return path
    return None


def _format_validation_error(origin: str, exc: ValidationError) -> str:
    problems = [_format_problem(err) for err in exc.errors()[:3]]
    more = len(exc.errors()) - len(problems)
    tail = f"; and {more} more" if more > 0 else ""
    return f"{origin}: " + "; ".join(problems) + tail


def _format_problem(err: Any) -> str:
    loc = err.get("loc", ())
    field = ".".join(str(p) for p in loc) or "(top level)"
    msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
    if err.get("type") == "extra_forbidden":
        section = ".".join(str(p) for p in loc[:-1])
        known = _known_fields(loc[:-1])
        where = f" in [{section}]" if section else ""
        return f"unknown key '{loc[-1]}'{where}; known keys: {', '.join(known)}"
    if "input" in err and not isinstance(err["input"], dict) and err.get("type") != "value_error":
        msg = f"{msg} (got {err['input']!r})"
    return f"{field}: {msg}"


def _known_fields(loc: tuple) -> list[str]:
    model: type[BaseModel] = Config
    for part in loc:
        info = model.model_fields.get(str(part))
        if info is None or not isinstance(info.annotation, type) or not issubclass(info.annotation, BaseModel):
            return []
        model = info.annotation
    return sorted(model.model_fields)


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: TOML syntax error: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{path}: not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at offset {exc.start}); "
            "a config file is TOML, saved as UTF-8"
        ) from None
    except ValueError as exc:  # tomllib refuses e.g. an integer of thousands of digits
        raise ConfigError(f"{path}: cannot read the TOML: {str(exc).split(';')[0]}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config file: {exc.strerror}") from None


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


#: Environment variable -> (section, field, parser).
_ENV_FIELDS: dict[str, tuple[str, str]] = {
    "DEVICE": ("device", "url"),
    "FREQUENCIES": ("sweep", "frequencies"),
    "INTEGRATION_TIME": ("sweep", "integration_time_us"),
    "OUTPUT_DIR": ("output", "directory"),
    "CALIBRATION": ("solver", "calibration"),
}


def _env_overrides(environ: dict[str, str]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for name, (section, field) in _ENV_FIELDS.items():
        value = environ.get(ENV_PREFIX + name)
        if value is None:
            continue
        if not value.strip():  # never a silent fall-back to the default
            raise ConfigError(f"{ENV_PREFIX}{name} is set but empty; unset it or give a value")
        if field == "integration_time_us":
            try:
                value = parse_integration_time(value)
            except ConfigError as exc:
                raise ConfigError(f"{ENV_PREFIX}{name}: {exc}") from None
            if value != "auto":  # a time given here overrides a file's "auto"
                out.setdefault(section, {})["auto_exposure"] = False
        out.setdefault(section, {})[field] = value
    return out


def load_config(
    path: str | os.PathLike | None = None,
    *,
    overrides: dict[str, dict[str, Any]] | None = None,
    environ: dict[str, str] | None = None,
    search: bool = True,
) -> Config:
    """Build the effective configuration.

    Parameters
    ----------
    path : path-like, optional
        Explicit config file (``--config``).
    overrides : dict, optional
        ``{section: {field: value}}`` from command-line flags; highest precedence.
    environ : dict, optional
        Environment to read ``MPITOF_*`` from (default ``os.environ``).
    search : bool
        Whether to look for a config file on the search path when ``path`` and
        ``$MPITOF_CONFIG`` are unset.

    Raises
    ------
    ConfigError
        For a missing explicit file, TOML syntax errors (with line and column),
        unknown keys, wrong types and out-of-range values; the message names the
        file or variable and the field.
    """
    environ = dict(os.environ if environ is None else environ)
    wanted = path is not None or search or environ.get("MPITOF_CONFIG") is not None
    file_path = find_config_file(path, environ) if wanted else None
    layers: list[tuple[str, dict[str, Any]]] = []
    data: dict[str, Any] = {}
    if file_path is not None:
        file_data = _read_toml(file_path)
        _validate(str(file_path), file_data)
        data = _merge(data, file_data)
    env = _env_overrides(environ)
    if env:
        layers.append(("environment (MPITOF_*)", env))
    if overrides:
        layers.append(("command line", overrides))
    for origin, layer in layers:
        _validate(origin, layer)
        data = _merge(data, layer)
    return _validate(str(file_path) if file_path else "configuration", data)


def _validate(origin: str, data: dict[str, Any]) -> Config:
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(origin, exc)) from None
