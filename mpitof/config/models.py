"""The configuration models: one pydantic model per TOML table, with its limits.

Owns :class:`Config` and its sections (:class:`DeviceConfig`, :class:`SweepConfig`,
:class:`OutputConfig`, :class:`SolverConfig`, :class:`AdaptiveConfig`, :class:`DaemonConfig`), their
defaults (``configs/default.toml`` spells them out) and the check of
``[output] filename_template``.  Reading files and the environment is in
:mod:`mpitof.config.loading`.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from mpitof.config.parsing import frequency_spec_text, parse_frequencies, parse_length_m, parse_roi, parse_time_s
from mpitof.constants import DEFAULT_INTEGRATION_TIME_US
from mpitof.driver.lens import Lens
from mpitof.errors import ConfigError

#: Device used when none is configured anywhere: the embedded emulator.
DEFAULT_DEVICE_URL = "emulator://paper"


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
    lens: Lens | None = None
    """Lens intrinsics that override the board's (``{fx, fy, cx, cy, k1, k2, k3}``,
    sensor pixels): recorded in a sweep's ``@config`` and used by ``mpitof export``."""


class SweepConfig(_Model):
    """What to capture."""

    frequencies: str = "77"
    """Frequency indices n (f = n*f0): a count N (1..N), a range ``3:40`` or a list ``1,2,5,9``."""
    integration_time_us: float = Field(DEFAULT_INTEGRATION_TIME_US, gt=0)
    """Integration time per frame, microseconds (the board's limits are checked at capture).
    ``"auto"`` in a file, ``MPITOF_INTEGRATION_TIME=auto`` or ``-t auto`` sets
    :attr:`auto_exposure` instead, and leaves this at its default."""
    auto_exposure: bool = False
    """Choose the integration time from a short pre-exposure before each sweep
    (:func:`mpitof.capture.exposure.auto_exposure`); ``integration_time_us`` is then unused."""
    buckets: int = Field(4, ge=1, le=16)
    """Buckets per frame: 4, or 8 on a protocol 1.1 board (the board's allowed counts are checked at capture)."""
    phase_shift_steps: int = Field(0, ge=0, le=65535)
    """Phase shift of the illumination at every frequency, PLL steps of 2pi/(8C) (checked against each frequency's reach at capture)."""
    roi: str | None = None
    """Region of interest read out at the sensor, ``x0:x1,y0:y1`` in sensor pixels, half-open (protocol 1.2 boards; unset: the whole sensor; checked against the sensor's size at capture)."""

    @field_validator("roi")
    @classmethod
    def _roi_check(cls, value: str | None) -> str | None:
        if value is not None:
            try:
                parse_roi(value)
            except ConfigError as exc:
                raise ValueError(str(exc)) from None
        return value

    @property
    def roi_window(self) -> tuple[int, int, int, int] | None:
        """:attr:`roi` as ``(x0, x1, y0, y1)``, or None for the whole sensor."""
        return None if self.roi is None else parse_roi(self.roi)

    @model_validator(mode="before")
    @classmethod
    def _auto_time(cls, data: Any) -> Any:
        """``integration_time_us = "auto"`` is ``auto_exposure = true``; a number, ``false``."""
        if not isinstance(data, dict) or "integration_time_us" not in data:
            return data
        value = data["integration_time_us"]
        data = dict(data)
        if isinstance(value, str) and value.strip().lower() == "auto":
            del data["integration_time_us"]
            data["auto_exposure"] = True
        elif "auto_exposure" not in data:
            data["auto_exposure"] = False
        return data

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
    harmonics: Literal["auto", "on", "off"] = "auto"
    """Harmonic atoms: ``auto`` when the calibration measured the harmonics, ``on`` requires them, ``off`` never."""
    amplitudes: Literal["auto", "complex", "physical"] = "auto"
    """Amplitude model: ``auto`` is real and non-negative (``physical``) on calibrated data, ``complex`` otherwise."""
    scheduler: str | None = None
    """A Dask scheduler (``tcp://HOST:8786`` or ``tls://HOST:8786``) that decomposes the daemon's
    completed sweeps instead of its local worker process; unset: the local worker."""
    scheduler_timeout_s: float = Field(10.0, gt=0, le=600)
    """Seconds the daemon waits for the scheduler to answer before a decomposition fails."""

    @field_validator("scheduler")
    @classmethod
    def _scheduler(cls, value: str | None) -> str | None:
        if value is None:
            return None
        text = value.strip()
        scheme, sep, rest = text.partition("://")
        host, colon, port = rest.rpartition(":")
        if (
            not sep or scheme not in ("tcp", "tls") or not colon or not host or "/" in rest
            or not port.isascii() or not port.isdigit() or not 0 < int(port) < 65536
        ):
            raise ValueError(
                f"{value!r} is not a scheduler address: give tcp://HOST:PORT or tls://HOST:PORT (e.g. tcp://10.0.0.5:8786)"
            )
        return text


class AdaptiveConfig(_Model):
    """Adaptive sweeps (``mpitof capture --adaptive``): capture only the frequencies the scene needs."""

    enabled: bool = False
    """Capture adaptively: a first stage spanning ``[sweep] frequencies``, then only what the pixels short of the target need."""
    target_depth_std: float = Field(0.01, gt=0)
    """A pixel is done once its path count is settled and every path's depth std is at most this, metres (or text with a unit: "1cm", "10mm")."""
    max_frames: int | None = Field(None, ge=1)
    """Most frames the sweep may capture, its first stage included; unset: no limit but the candidates."""
    max_time: float | None = Field(None, gt=0)
    """Most capture time, seconds (or text with a unit: "2s", "500ms"): exposure plus the host's time between stages; unset: no limit."""

    @property
    def target_depth_std_m(self) -> float:
        """``target_depth_std``, metres (the name :class:`~mpitof.capture.adaptive.AdaptiveSettings` uses)."""
        return float(self.target_depth_std)

    @property
    def max_time_s(self) -> float | None:
        """``max_time``, seconds (the name :class:`~mpitof.capture.adaptive.AdaptiveSettings` uses)."""
        return self.max_time

    @field_validator("target_depth_std", "max_time", mode="before")
    @classmethod
    def _with_unit(cls, value: Any, info: ValidationInfo) -> Any:
        """A length (``1cm``) or a time (``2s``) written with its unit, as the flags take them."""
        if isinstance(value, str):
            name = str(info.field_name)
            parse = parse_length_m if name == "target_depth_std" else parse_time_s
            try:
                return parse(value, what=name)
            except ConfigError as exc:
                raise ValueError(str(exc).removeprefix(f"{name}: ")) from None
        return value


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
    adaptive: AdaptiveConfig = Field(default_factory=AdaptiveConfig)
    """Adaptive sweeps."""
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
