"""Configuration: pydantic models, TOML files, environment variables and flags.

Precedence, highest first:

1. command-line flags;
2. environment variables (``MPITOF_DEVICE``, ``MPITOF_FREQUENCIES``,
   ``MPITOF_INTEGRATION_TIME``, ``MPITOF_OUTPUT_DIR``, ``MPITOF_CALIBRATION``);
3. the config file: ``--config FILE``, else ``$MPITOF_CONFIG``, else the first that
   exists of ``./mpitof.toml``, ``$XDG_CONFIG_HOME/mpitof/config.toml`` (default
   ``~/.config/mpitof/config.toml``) and ``/etc/mpitof/config.toml``;
4. the defaults, which are the models' defaults below (``configs/default.toml``
   spells them out).

A bad value anywhere raises :class:`~mpitof.errors.ConfigError` with one line that
names the file (or variable, or flag), the field and what is wrong.
"""

from __future__ import annotations

import os
import re
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from mpitof.constants import DEFAULT_INTEGRATION_TIME_US
from mpitof.errors import ConfigError

#: Device used when none is configured anywhere: the embedded emulator.
DEFAULT_DEVICE_URL = "emulator://paper"

ENV_PREFIX = "MPITOF_"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class DeviceConfig(_Model):
    """Which board to talk to, and how patiently."""

    url: str | None = None
    """Device URL (see docs/urls.md); unset means the embedded emulator."""
    timeout_s: float = Field(2.0, gt=0, le=600)
    """Seconds to wait for one reply before retrying."""
    retries: int = Field(5, ge=0, le=100)
    """Retries per command or chunk before the device is declared lost."""


class SweepConfig(_Model):
    """What to capture."""

    frequencies: str = "77"
    """Frequency indices n (f = n*f0): a count N (1..N), a range ``3:40`` or a list ``1,2,5,9``."""
    integration_time_us: float = Field(DEFAULT_INTEGRATION_TIME_US, gt=0)
    """Integration time per frame, microseconds (the board's limits are checked at capture)."""

    @field_validator("frequencies", mode="before")
    @classmethod
    def _accept_ints(cls, value: Any) -> Any:
        return frequency_spec_text(value)

    @field_validator("frequencies")
    @classmethod
    def _parse_check(cls, value: str) -> str:
        try:
            parse_frequencies(value)
        except ConfigError as exc:
            raise ValueError(str(exc).removeprefix("frequencies: ")) from None
        return value


class OutputConfig(_Model):
    """Where sweep files go."""

    directory: Path = Path("captures")
    """Directory for new sweep files (created if missing)."""
    filename_template: str = "sweep-{date}-{n:04d}.h5"
    """File name; ``{n}`` auto-increments to the first free number, ``{date}`` is YYYYMMDD."""

    @field_validator("filename_template")
    @classmethod
    def _template_ok(cls, value: str) -> str:
        if "/" in value or "\\" in value:
            raise ValueError("must be a file name, not a path (set output.directory instead)")
        if "{n" not in value:
            raise ValueError("must contain {n} so that file names auto-increment")
        try:
            value.format(n=1, date="20260101")
        except (KeyError, IndexError, ValueError) as exc:
            raise ValueError(f"bad placeholder: {exc}; use {{n}} and {{date}}") from None
        return value


class SolverConfig(_Model):
    """How completed sweeps are decomposed."""

    enabled: bool = True
    """Decompose each completed sweep right after capture."""
    max_components: int = Field(3, ge=1, le=8)
    """Most paths K per pixel."""
    method: Literal["auto", "omp"] = "auto"
    """``auto``: off-grid refinement at the CRB; ``omp``: the paper's grid OMP."""
    noise_sigma: float | None = Field(None, gt=0)
    """Phasor noise sqrt(E|n|^2) per sample, counts; unset: estimated per pixel from the raw counts."""
    calibration: Path | None = None
    """Calibration file (``mpitof calibrate``) applied before decomposing; unset means none."""


class DaemonConfig(_Model):
    """The capture daemon (``mpitof daemon``, ``docs/daemon.md``)."""

    socket_directory: Path = Path("/run/mpitof")
    """Directory of the control socket ``mpitof.sock`` (created mode 0750 if missing)."""
    lock_directory: Path = Path("/run/lock/mpitof")
    """System-wide directory of the per-device lock files (one per device identity, whatever the URL's spelling or the socket directory)."""
    data_root: Path | None = None
    """Sweep files are written under here and request paths must resolve inside it; unset means output.directory."""
    state_directory: Path | None = None
    """Where the journal of sweeps is kept; unset means ``<data_root>/.mpitof``."""
    allowed_group: str | None = None
    """Group (name or number) allowed on the socket besides root and the daemon's user; unset means the daemon user's primary group."""
    queue_size: int = Field(16, ge=1, le=10_000)
    """Most sweep plans waiting in the queue; more are refused with HTTP 429."""
    history_size: int = Field(500, ge=10, le=100_000)
    """Finished sweep plans kept for listing (older ones are forgotten)."""
    max_body_bytes: int = Field(65_536, ge=1_024, le=16_777_216)
    """Largest request body accepted, bytes; larger ones are refused with HTTP 413 before parsing."""
    resume_incomplete: Literal["resume", "report"] = "resume"
    """After a crash or stop: ``resume`` finishes interrupted sweeps, ``report`` only lists them."""
    link_reconnect_timeout_s: float = Field(5.0, ge=0, le=600)
    """Time the driver spends re-opening a failed link inside a sweep before the daemon re-opens the device."""
    reopen_backoff_s: float = Field(0.5, gt=0, le=60)
    """First pause before re-opening a lost device, seconds; it doubles up to reopen_max_backoff_s."""
    reopen_max_backoff_s: float = Field(30.0, gt=0, le=3600)
    """Longest pause between attempts to re-open a lost device, seconds."""
    resume_attempts: int = Field(5, ge=1, le=1_000)
    """Device errors in a row without a new frame before a sweep is declared failed."""
    stop_timeout_s: float = Field(10.0, gt=0, le=80)
    """Longest wait at SIGTERM for the frame in flight and the files to close, seconds."""
    tcp_enabled: bool = False
    """Also serve the API over TCP (needs tcp_token_file: every request must carry the bearer token)."""
    tcp_host: str = "127.0.0.1"
    """Address the TCP listener binds to."""
    tcp_port: int = Field(7341, ge=0, le=65_535)
    """TCP port (0 picks a free one, logged at start)."""
    tcp_token_file: Path | None = None
    """File holding the bearer token for TCP clients (not readable by others: chmod 600 or 640)."""
    access_log: bool = False
    """Log every HTTP request as one line."""
    header_timeout_s: float = Field(10.0, gt=0, le=600)
    """Longest time from a connection (or the end of its last answer) to the end of the next request's headers; slower connections are closed."""
    body_timeout_s: float = Field(10.0, gt=0, le=600)
    """Longest time for a request body to arrive once its headers have; a slower one gets 408."""
    max_connections_unix: int = Field(512, ge=1, le=100_000)
    """Most connections open at once on the Unix socket; more are answered 503 and closed."""
    max_connections_tcp: int = Field(128, ge=1, le=100_000)
    """Most connections open at once on the TCP listener (its own budget: TCP never starves the Unix socket)."""


class Config(_Model):
    """The whole mpitof configuration (one TOML file, one table per section)."""

    device: DeviceConfig = Field(default_factory=DeviceConfig)
    """The board."""
    sweep: SweepConfig = Field(default_factory=SweepConfig)
    """The sweep plan."""
    output: OutputConfig = Field(default_factory=OutputConfig)
    """Sweep files."""
    solver: SolverConfig = Field(default_factory=SolverConfig)
    """Decomposition."""
    daemon: DaemonConfig = Field(default_factory=DaemonConfig)
    """The capture daemon."""

    @property
    def device_url(self) -> str:
        """The configured URL, or the embedded emulator when none is set."""
        return self.device.url or DEFAULT_DEVICE_URL

    @property
    def device_configured(self) -> bool:
        """Whether a device URL was set anywhere (else the emulator stands in)."""
        return self.device.url is not None


# --------------------------------------------------------------------------- parsing


def frequency_spec_text(value: Any, *, max_items: int | None = None) -> Any:
    """Turn an integer or a list of integers (from TOML or JSON) into the text form
    of a frequency specification; anything else is returned as it is.

    Raises
    ------
    ValueError
        For a boolean, or a list that holds anything but integers (or more than
        ``max_items`` of them).
    """
    if isinstance(value, bool):
        raise ValueError("expected a count, a range 'a:b' or a list")
    if isinstance(value, int):
        return str(value)
    if isinstance(value, list):
        too_many = max_items is not None and len(value) > max_items
        if too_many or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            raise ValueError("a list of frequencies must hold integer indices")
        return ",".join(str(v) for v in value)
    return value


def parse_frequencies(spec: str, max_index: int | None = None) -> list[int]:
    """Parse a frequency-index specification.

    Parameters
    ----------
    spec : str
        ``"77"`` (a count: indices 1..77), ``"3:40"`` (inclusive range), or a
        comma-separated list of indices and ranges such as ``"1,2,5,9"`` or
        ``"1:10,20"``.
    max_index : int, optional
        The board's highest index; indices above it are refused.

    Returns
    -------
    list of int
        Sorted, distinct indices, all >= 1.

    Raises
    ------
    ConfigError
        For malformed text, zero or negative indices, duplicates, or indices above
        ``max_index``.
    """
    text = str(spec).strip()
    if not text:
        raise ConfigError("frequencies: empty; give a count (77), a range (3:40) or a list (1,2,5,9)")
    indices: list[int] = []
    if re.fullmatch(r"\d+", text):
        count = int(text)
        if count < 1:
            raise ConfigError(f"frequencies: count {count} must be at least 1")
        indices = list(range(1, count + 1))
    else:
        for item in text.split(","):
            item = item.strip()
            m = re.fullmatch(r"(-?\d+)\s*:\s*(-?\d+)", item)
            if m:
                lo, hi = int(m.group(1)), int(m.group(2))
                if lo > hi:
                    raise ConfigError(f"frequencies: range {item!r} runs backwards; write {hi}:{lo}")
                indices.extend(range(lo, hi + 1))
            elif re.fullmatch(r"-?\d+", item):
                indices.append(int(item))
            else:
                raise ConfigError(
                    f"frequencies: cannot read {item!r} in {text!r}; "
                    "give a count (77), a range (3:40) or a list (1,2,5,9)"
                )
    bad = [n for n in indices if n < 1]
    if bad:
        raise ConfigError(f"frequencies: index {bad[0]} is not allowed; indices start at 1 (f = n*f0)")
    if len(set(indices)) != len(indices):
        dup = sorted({n for n in indices if indices.count(n) > 1})
        raise ConfigError(f"frequencies: index {dup[0]} is given twice in {text!r}")
    if max_index is not None:
        over = [n for n in indices if n > max_index]
        if over:
            raise ConfigError(
                f"frequencies: index {over[0]} is above the board's highest index {max_index}; "
                f"allowed 1..{max_index}"
            )
    return sorted(indices)


_UNITS_US = {"us": 1.0, "µs": 1.0, "μs": 1.0, "ms": 1e3, "s": 1e6}


def parse_duration_us(text: str) -> float:
    """Parse an integration time such as ``47ms``, ``47000us``, ``0.047s`` or ``47000``.

    A bare number is microseconds.  Raises :class:`ConfigError` for anything else.
    """
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][-+]?\d+)?)\s*([a-zµμ]*)\s*", str(text))
    if not m or m.group(2) not in {"", *_UNITS_US}:
        raise ConfigError(
            f"integration time: cannot read {text!r}; write e.g. 47ms, 47000us or 0.047s"
        )
    return float(m.group(1)) * _UNITS_US.get(m.group(2), 1.0)


# --------------------------------------------------------------------------- loading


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
        if value is None or value == "":
            continue
        if field == "integration_time_us":
            try:
                value = parse_duration_us(value)
            except ConfigError as exc:
                raise ConfigError(f"{ENV_PREFIX}{name}: {exc}") from None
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
    wanted = path or search or environ.get("MPITOF_CONFIG")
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
