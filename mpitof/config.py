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

import math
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

    @field_validator("url")
    @classmethod
    def _url_not_blank(cls, value: str | None) -> str | None:
        if value is not None and not value.strip():
            raise ValueError("empty device URL; give one (e.g. usb://1209:0001) or leave it unset for the emulator")
        return value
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
    """File name: ``{n}`` (the first free number; a spec such as ``04d``, width <= 12) and ``{date}`` (YYYYMMDD)."""

    @field_validator("filename_template")
    @classmethod
    def _template_ok(cls, value: str) -> str:
        return check_filename_template(value)


#: Widest ``{n:0Wd}`` a file name template may ask for.
MAX_TEMPLATE_WIDTH = 12
_N_SPEC = re.compile(r"(0?)([0-9]{0,2})d?", flags=re.ASCII)


def check_filename_template(value: str) -> str:
    """Check ``[output] filename_template``: a file name with ``{n}`` and ``{date}``.

    Only those two fields are allowed, without attribute access, indexing or
    conversions (``{n.__class__}``, ``{n!r}``); ``{n}`` takes a plain integer spec
    such as ``04d`` of width at most :data:`MAX_TEMPLATE_WIDTH`, ``{date}`` none.
    ``{{`` and ``}}`` are literal braces.

    Raises
    ------
    ValueError
        Naming what is wrong.
    """
    import string

    if "/" in value or "\\" in value or "\0" in value:
        raise ValueError("must be a file name, not a path (set output.directory instead)")
    try:
        parts = list(string.Formatter().parse(value))
    except ValueError as exc:
        raise ValueError(f"bad placeholder: {exc}; use {{n}} and {{date}}") from None
    fields = []
    for _literal, name, spec, conversion in parts:
        if name is None:
            continue
        if name not in ("n", "date") or conversion is not None:
            shown = "{" + name + (f"!{conversion}" if conversion else "") + "}"
            raise ValueError(f"bad placeholder {shown}; only {{n}} and {{date}} are allowed")
        if name == "n":
            m = _N_SPEC.fullmatch(spec)
            if m is None:
                raise ValueError(f"bad format {{n:{spec}}}; use {{n}} or a zero-padded width such as {{n:04d}}")
            if m.group(2) and int(m.group(2)) > MAX_TEMPLATE_WIDTH:
                raise ValueError(f"{{n:{spec}}} is wider than {MAX_TEMPLATE_WIDTH} digits")
        elif spec:
            raise ValueError(f"bad format {{date:{spec}}}; {{date}} takes no format")
        fields.append(name)
    if "n" not in fields:
        raise ValueError("must contain {n} so that file names auto-increment")
    sample = value.format(n=10**MAX_TEMPLATE_WIDTH - 1, date="20260101")
    if len(sample.encode("utf-8")) > 255:
        raise ValueError("makes file names longer than 255 bytes")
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
    of a frequency specification; text is returned as it is.

    Integers are bounded before they are turned into text (a huge one is refused,
    not expanded), and booleans and floats are refused: ``true`` is not a count and
    ``3.0`` is not an index.

    Raises
    ------
    ValueError
        For a boolean, a float or any other non-integer, non-text value, an integer
        of more than :data:`MAX_INDEX_DIGITS` digits, or a list that holds anything
        but such integers (or more than ``max_items`` of them).
    """
    if isinstance(value, str):
        return value
    if isinstance(value, bool):
        raise ValueError("expected a count, a range 'a:b' or a list of indices, got a boolean")
    if isinstance(value, int):
        return _bounded_int_text(value)
    if isinstance(value, list):
        too_many = max_items is not None and len(value) > max_items
        if too_many or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            raise ValueError("a list of frequencies must hold integer indices")
        return ",".join(_bounded_int_text(v) for v in value)
    raise ValueError(
        f"expected a count, a range 'a:b' or a list of indices, got a {type(value).__name__}"
    )


def _bounded_int_text(value: int) -> str:
    if abs(value) > MAX_PROTOCOL_INDEX:
        if value.bit_length() > 64:  # never turned into digits: it may have thousands
            shown = f"of about {int(value.bit_length() * 0.30103) + 1} digits"
        else:
            shown = str(value)
        raise ValueError(f"index {shown} is out of range; indices are 1..{MAX_PROTOCOL_INDEX} at most")
    return str(value)


#: Highest frequency index the wire protocol can carry (a u16); a board's own top
#: (``max_frequency_index``, 77 on the paper's board) is lower.
MAX_PROTOCOL_INDEX = 0xFFFF
#: Longest frequency specification accepted, characters.
MAX_SPEC_CHARS = 2_000
#: Most digits read as one number; longer ones are refused without conversion.
MAX_INDEX_DIGITS = 9

_GRAMMAR = "give a count (77), a range (3:40) or a list (1,2,5,9)"
_NUMBER = r"-?[0-9]+"
_RANGE = re.compile(rf"({_NUMBER})[ \t]*:[ \t]*({_NUMBER})")
_SINGLE = re.compile(_NUMBER)


def _short_number(digits: str) -> str:
    return digits if len(digits) <= 12 else f"{digits[:6]}...({len(digits)} digits)"


def _short_text(text: str) -> str:
    """``repr(text)``, cut to about 60 characters (control characters stay escaped)."""
    shown = repr(text)
    return shown if len(shown) <= 64 else shown[:60] + "..."


def parse_frequencies(spec: str, max_index: int | None = None) -> list[int]:
    """Parse a frequency-index specification.

    Every count, index and range is checked against the top index before anything
    is expanded, and overlaps are found by sorting the ranges, so the work is
    bounded by the length of the text and by the top index, whatever the text says.

    Parameters
    ----------
    spec : str
        ``"77"`` (a count: indices 1..77), ``"3:40"`` (inclusive range), or a
        comma-separated list of indices and ranges such as ``"1,2,5,9"`` or
        ``"1:10,20"``.  Digits are ASCII ``0-9`` only; at most
        :data:`MAX_SPEC_CHARS` characters.
    max_index : int, optional
        The board's highest index; indices above it are refused.  Without it the
        protocol's highest index, :data:`MAX_PROTOCOL_INDEX`, applies.

    Returns
    -------
    list of int
        Sorted, distinct indices, all >= 1.

    Raises
    ------
    ConfigError
        For text that is empty, too long or malformed, zero or negative indices,
        ranges that run backwards, duplicates or overlaps, or indices above the top.
    """
    if not isinstance(spec, str):
        try:
            spec = frequency_spec_text(spec)
        except ValueError as exc:
            raise ConfigError(f"frequencies: {exc}") from None
    if len(spec) > MAX_SPEC_CHARS:
        raise ConfigError(
            f"frequencies: the specification is {len(spec)} characters long, more than "
            f"{MAX_SPEC_CHARS}; use ranges (1:77)"
        )
    text = spec.strip()
    if not text:
        raise ConfigError(f"frequencies: empty; {_GRAMMAR}")
    top = MAX_PROTOCOL_INDEX if max_index is None else int(max_index)
    whose = "the protocol's" if max_index is None else "the board's"
    intervals: list[tuple[int, int]] = []
    if re.fullmatch("[0-9]+", text):
        count = _index(text, top, whose, text, what="count")
        if count < 1:
            raise ConfigError(f"frequencies: count {count} must be at least 1")
        intervals.append((1, count))
    else:
        for item in text.split(","):
            item = item.strip(" \t\r\n")
            m = _RANGE.fullmatch(item)
            if m:
                lo = _index(m.group(1), top, whose, text)
                hi = _index(m.group(2), top, whose, text)
                if lo > hi:
                    raise ConfigError(f"frequencies: range {item!r} runs backwards; write {hi}:{lo}")
                intervals.append((lo, hi))
            elif _SINGLE.fullmatch(item):
                n = _index(item, top, whose, text)
                intervals.append((n, n))
            else:
                where = "" if item == text else f" in {_short_text(text)}"
                raise ConfigError(f"frequencies: cannot read {_short_text(item)}{where}; {_GRAMMAR}")
    intervals.sort()
    for (_, prev_hi), (lo, _) in zip(intervals, intervals[1:]):
        if lo <= prev_hi:
            raise ConfigError(f"frequencies: index {lo} is given twice in {_short_text(text)}")
    indices: list[int] = []
    for lo, hi in intervals:  # distinct and within 1..top: at most `top` indices
        indices.extend(range(lo, hi + 1))
    return indices


def _index(digits: str, top: int, whose: str, text: str, *, what: str = "index") -> int:
    """One number of the grammar, checked against 1..top before it is used."""
    negative = digits.startswith("-")
    body = digits.lstrip("-")
    if negative:
        shown = _short_number(body)
        raise ConfigError(f"frequencies: index -{shown} is not allowed; indices start at 1 (f = n*f0)")
    if len(body.lstrip("0")) > MAX_INDEX_DIGITS:
        raise ConfigError(
            f"frequencies: {what} {_short_number(body)} is above {whose} highest index {top}; "
            f"allowed 1..{top}"
        )
    value = int(body, 10)
    if value == 0 and what == "index":
        raise ConfigError("frequencies: index 0 is not allowed; indices start at 1 (f = n*f0)")
    if value > top:
        raise ConfigError(
            f"frequencies: {what} {value} is above {whose} highest index {top}; allowed 1..{top}"
        )
    return value


_UNITS_US = {"us": 1.0, "µs": 1.0, "μs": 1.0, "ms": 1e3, "s": 1e6}


def parse_duration_us(text: str) -> float:
    """Parse an integration time such as ``47ms``, ``47000us``, ``0.047s`` or ``47000``.

    A bare number is microseconds.  Digits are ASCII only.  Raises
    :class:`ConfigError` for anything else, or for a value too large to be finite.
    """
    m = re.fullmatch(
        r"\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]{1,4})?)\s*([a-zµμ]*)\s*", str(text), flags=re.ASCII
    )
    if not m or m.group(2) not in {"", *_UNITS_US}:
        raise ConfigError(
            f"integration time: cannot read {_short_text(str(text))}; write e.g. 47ms, 47000us or 0.047s "
            "(a bare number is microseconds)"
        )
    value = float(m.group(1)) * _UNITS_US.get(m.group(2), 1.0)
    if not math.isfinite(value):
        raise ConfigError(f"integration time: {_short_text(str(text))} is too large; write e.g. 47ms")
    return value


def ascii_int(text: str) -> int:
    """``int(text)`` for ASCII decimal digits only (an optional sign, no ``_``).

    Python's ``int()`` also reads other scripts' digits (``'٣'``) and underscores;
    every number mpitof reads from text goes through here or :func:`ascii_float`.

    Raises
    ------
    ValueError
        For anything else, or more than 18 digits.
    """
    if not re.fullmatch(r"\s*[-+]?[0-9]{1,18}\s*", str(text), flags=re.ASCII):
        raise ValueError(f"expected an integer written in ASCII digits 0-9, got {_short_text(str(text))}")
    return int(text, 10)


def ascii_float(text: str) -> float:
    """``float(text)`` for ASCII decimal notation only (``1.5``, ``-2e-3``), finite.

    Raises
    ------
    ValueError
        For anything else (other scripts' digits, ``_``, ``inf``, ``nan``, hex).
    """
    if not re.fullmatch(r"\s*[-+]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][-+]?[0-9]{1,4})?\s*", str(text), flags=re.ASCII):
        raise ValueError(f"expected a number written in ASCII digits 0-9, got {_short_text(str(text))}")
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{_short_text(str(text))} is too large")
    return value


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
