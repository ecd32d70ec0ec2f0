"""A recorded sweep played back as a board: the ``replay://`` device.

:func:`make_replay_board` reads a sweep file (``docs/file-format.md``) and builds
a :class:`~mpitof.emulator.board.Board` that speaks the wire protocol as the
emulator does, with a :class:`ReplayCore` behind its packets and a
:class:`ReplaySensor` in place of the sensor physics:

- IDENTIFY reports the recorded board: its serial number, firmware (and so its
  protocol version and features), EMULATOR flag (the file's ``source``), base
  frequency and reference clock, all from the file's ``@device``;
- a frame's buckets are the recorded raw buckets of that frequency, bit for bit,
  and its header carries the recorded frequency read back and temperature;
- the board accepts only what the file holds: a frequency index that has no
  captured frame, another integration time, another bucket count or phase shift,
  or another readout window than the recorded one is refused with an ERROR reply
  that names what the file has (the host raises
  :class:`~mpitof.errors.BoardError`).

The clock is simulated unless ``realtime=1``: an exposure costs no wall-clock
time, so a replay runs as fast as the host reads frames.  Several frames of the
same frequency (and integration time, phase shift) are played in the order they
were recorded, starting again from the first after the last.
"""

from __future__ import annotations

import functools
import math
import os
from collections import Counter, OrderedDict, defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mpitof import constants
from mpitof.driver.lens import Lens
from mpitof.emulator.board import Board
from mpitof.emulator.clock import Clock, RealTimeClock, SimulatedClock
from mpitof.emulator.core import BoardCore, Refusal
from mpitof.emulator.frames import Exposure
from mpitof.emulator.pll import PllSetting
from mpitof.errors import ConfigError, DeviceNotFound, StorageError
from mpitof.protocol import DEFAULT_BUCKETS, ErrorCode, Register
from mpitof.protocol.messages import SERIAL_NUMBER_BYTES

__all__ = ["REPLAY_OPTIONS", "Recording", "ReplayCore", "ReplaySensor", "load_recording", "make_replay_board"]

#: Query options of a ``replay://`` URL.
REPLAY_OPTIONS = ("realtime",)
#: Serial number reported when the file records none the protocol can carry.
FALLBACK_SERIAL = "REPLAY"
#: Exposures whose recorded frame is remembered (more than any frame buffer holds).
_ASSIGNED_KEPT = 64
#: Longest list of frequency indices an error message spells out.
_MAX_LISTED = 150


@dataclass(frozen=True)
class Recording:
    """The captured frames of a sweep file and what it records of its board.

    Attributes
    ----------
    path : Path
    raw : (F, N, H, W) uint16 ndarray
        The captured frames (an adaptive sweep's in capture order).
    frequency_index, frequency_hz, integration_time_us, temperature_c, phase_shift_steps, phase_shift_rad : (F,) ndarray
        Each frame's header as recorded.
    roi : (x0, x1, y0, y1) or None
        The recorded readout window; None: the whole sensor.
    width, height : int
        The sensor's size (the frames' for a sweep of the whole sensor).
    device : dict
        The file's ``@device``.
    emulator : bool
        The file's ``source`` is ``emulator``.
    """

    path: Path
    raw: np.ndarray
    frequency_index: np.ndarray
    frequency_hz: np.ndarray
    integration_time_us: np.ndarray
    temperature_c: np.ndarray
    phase_shift_steps: np.ndarray
    phase_shift_rad: np.ndarray
    roi: tuple[int, int, int, int] | None
    width: int
    height: int
    device: dict[str, Any]
    emulator: bool

    @property
    def buckets(self) -> int:
        """Buckets per frame, N."""
        return int(self.raw.shape[1])

    @property
    def reference_clock_hz(self) -> int:
        """The recorded board's reference clock (the emulator's 50 MHz if not recorded)."""
        from mpitof.emulator.board import REFERENCE_CLOCK_HZ

        return _positive_int(self.device.get("reference_clock_hz"), REFERENCE_CLOCK_HZ)

    @property
    def base_frequency_hz(self) -> int:
        """The recorded board's base frequency f0, Hz."""
        return _positive_int(self.device.get("base_frequency_hz"), round(constants.BASE_FREQUENCY_HZ))

    def cycles(self) -> np.ndarray:
        """Each frame's integration time in reference-clock cycles."""
        return np.rint(self.integration_time_us * self.reference_clock_hz / 1e6).astype(np.int64)

    def indices_text(self) -> str:
        """The captured frequency indices, as ranges: ``1..4, 6..77``."""
        return _ranges(sorted({int(n) for n in self.frequency_index}))

    def integration_text(self) -> str:
        """The recorded integration times, ``47000 us``."""
        return ", ".join(f"{t:g} us" for t in sorted({float(t) for t in self.integration_time_us}))


def load_recording(path: str | Path, url: str | None = None) -> Recording:
    """Read the captured frames of a sweep file for replay.

    Parameters
    ----------
    path : path-like
        A sweep file written by ``mpitof capture`` (complete, partial or adaptive).
    url : str, optional
        The URL it was named by, to begin the error messages with.

    Returns
    -------
    Recording

    Raises
    ------
    DeviceNotFound
        If the file does not exist.
    ConfigError
        If it is not a sweep file (not HDF5, HDF5 without ``/entry``, a
        calibration file, a damaged file) or holds no captured frame.
    """
    path = Path(path)
    where = url or f"replay://{path}"
    use = "replay:// plays back a sweep file written by mpitof capture"
    if not path.exists():
        raise DeviceNotFound(f"{where}: no such file {str(path)!r}; {use}")
    if path.is_dir():
        raise ConfigError(f"{where}: {str(path)!r} is a directory, not a sweep file; {use}")
    kind = _file_kind(path)
    if kind is not None:
        raise ConfigError(f"{where}: {str(path)!r} is not a sweep file ({kind}); {use}")
    from mpitof.capture.reader import load_sweep

    try:
        sweep = load_sweep(path)
    except StorageError as exc:
        raise ConfigError(f"{where}: not a sweep file that can be replayed: {_one_line(exc)}") from None
    if len(sweep) == 0:
        raise ConfigError(f"{where}: {str(path)!r} holds no captured frame to replay")
    device = sweep.metadata.get("device") or {}
    if not isinstance(device, dict):
        device = {}
    raw = np.ascontiguousarray(sweep.raw, dtype=np.uint16)
    roi = None if sweep.roi is None else tuple(int(v) for v in sweep.roi)
    height, width = int(raw.shape[2]), int(raw.shape[3])
    if roi is not None:  # the sensor's size: recorded, else an emulator's option, else the PMD19k-2's
        sensor = _emulator_size(str(device.get("url", "")))
        width = _positive_int(device.get("width", sensor.get("width")), max(roi[1], constants.SENSOR_WIDTH))
        height = _positive_int(device.get("height", sensor.get("height")), max(roi[3], constants.SENSOR_HEIGHT))
        width, height = max(width, roi[1]), max(height, roi[3])
    source = str(device.get("source") or sweep.metadata.get("source") or "emulator")
    return Recording(
        path=path,
        raw=raw,
        frequency_index=np.asarray(sweep.frequency_index, dtype=np.int64),
        frequency_hz=np.asarray(sweep.frequency_hz, dtype=np.float64),
        integration_time_us=np.asarray(sweep.integration_time_us, dtype=np.float64),
        temperature_c=np.asarray(sweep.temperature_c, dtype=np.float64),
        phase_shift_steps=np.asarray(sweep.phase_shift_steps, dtype=np.int64),
        phase_shift_rad=np.asarray(sweep.phase_shift_rad, dtype=np.float64),
        roi=roi,  # type: ignore[arg-type]
        width=width,
        height=height,
        device=device,
        emulator=source != "hardware",
    )


def _emulator_size(url: str) -> dict[str, str]:
    """The ``width`` and ``height`` options of an emulator URL (a smaller emulated sensor)."""
    import urllib.parse

    if not url.lower().startswith("emulator"):
        return {}
    query = urllib.parse.urlsplit(url).query
    return {k: v for k, v in urllib.parse.parse_qsl(query) if k in ("width", "height")}


def _file_kind(path: Path) -> str | None:
    """Why ``path`` is not a sweep file (None when it may be one)."""
    import h5py

    try:
        if not h5py.is_hdf5(path):
            return "not HDF5"
    except OSError as exc:
        return f"cannot read it: {exc.strerror or exc}"
    try:
        with h5py.File(path, "r") as h5:
            if "calibration" in h5 and "entry" not in h5:
                return "it is a calibration file; give it to --calibration instead"
            if "entry" not in h5:
                return "HDF5 without /entry"
    except OSError:  # being written, or left by a killed writer: load_sweep opens it or says why
        return None
    return None


class ReplaySensor:
    """Hands out the recorded buckets in place of rendering them.

    :class:`ReplayCore` decides, when an exposure starts, which recorded frame it
    is (:meth:`assign`); the frame buffer then asks :meth:`render` for it.

    Parameters
    ----------
    recording : Recording
    """

    def __init__(self, recording: Recording):
        self.recording = recording
        self.width = recording.width
        self.height = recording.height
        #: The recorded board's lens (its ``@device`` lens, protocol 1.3), which a 1.3
        #: replay board reports in its lens registers; None: the default for the size.
        self.lens = _recorded_lens(recording.device)
        self._slots: OrderedDict[tuple[int, int], int] = OrderedDict()

    def assign(self, exposure: Exposure, slot: int) -> None:
        """Make ``slot`` the frame of ``exposure`` (by its frequency and exposure number)."""
        self._slots[(exposure.frequency_index, exposure.exposure_number)] = slot
        while len(self._slots) > _ASSIGNED_KEPT:  # a board keeps at most 16 frames
            self._slots.popitem(last=False)

    def render(
        self,
        frequency_hz: float,
        integration_time_us: float,
        *,
        frequency_index: int,
        exposure_number: int = 0,
        time_s: float = 0.0,
        phase_shift_rad: float = 0.0,
        n_buckets: int = DEFAULT_BUCKETS,
        temperature_c: float | None = None,
        window: tuple[int, int, int, int] | None = None,
    ) -> np.ndarray:
        """The recorded buckets of the exposure ``(frequency_index, exposure_number)``.

        Raises
        ------
        KeyError
            If no exposure with these numbers was assigned (the core always assigns).
        """
        return self.recording.raw[self._slots[(frequency_index, exposure_number)]]


class _RecordedPll(PllSetting):
    """A PLL setting that reports the frequency the recorded board read back."""

    __slots__ = ("recorded_hz",)
    recorded_hz: float

    def __init__(self, pll: PllSetting, recorded_hz: float):
        super().__init__(pll.m, pll.n, pll.c, pll.reference_clock_hz)
        object.__setattr__(self, "recorded_hz", float(recorded_hz))

    @property
    def frequency_hz(self) -> float:
        """The frequency read back when the sweep was recorded, Hz."""
        return self.recorded_hz


class ReplayCore(BoardCore):
    """The board's state, restricted to what the recording holds.

    Takes :class:`~mpitof.emulator.core.BoardCore`'s arguments and ``recording``.
    After power-on the integration time is the recording's (its first frame's), so
    a host that sets none gets the recorded frames.
    """

    def __init__(self, *args: Any, recording: Recording, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.recording = recording
        self.base_frequency_hz = recording.base_frequency_hz
        # IDENTIFY's range is the recording's, so that a host checks a plan against
        # it before the first frame (the rest of a range with gaps is refused here).
        self.min_frequency_index = int(recording.frequency_index.min())
        self.max_frequency_index = int(recording.frequency_index.max())
        cycles = recording.cycles()
        self._cycles = {int(c) for c in cycles}
        self.default_integration_cycles = int(cycles[0])
        self._frames: defaultdict[tuple[int, int, int], list[int]] = defaultdict(list)
        for slot, key in enumerate(zip(recording.frequency_index, cycles, recording.phase_shift_steps, strict=True)):
            self._frames[tuple(int(v) for v in key)].append(slot)  # type: ignore[index]
        self._first_hz: dict[int, float] = {}
        for n, hz in zip(recording.frequency_index, recording.frequency_hz, strict=True):
            self._first_hz.setdefault(int(n), float(hz))
        self._played: Counter[tuple[int, int, int]] = Counter()
        self._slot: int | None = None

    def power_on(self, boot_id: int) -> None:
        """Power on as the board does; the playback starts again from the first frames."""
        super().power_on(boot_id)
        self._played = Counter()
        self._slot = None

    def program_frequency(self, index: int) -> PllSetting:
        """Program frequency ``index``: only one the recording has a frame of."""
        if index not in self._first_hz:
            self._check_idle("change the frequency")
            raise Refusal(
                ErrorCode.OUT_OF_RANGE,
                _cut(f"frequency index {index} is not in the recording; it has n = {self.recording.indices_text()}"),
            )
        pll = _RecordedPll(super().program_frequency(index), self._first_hz[index])
        self.pll = pll
        return pll

    def set_integration_ns(self, ns: int) -> int:
        """Set the integration time: only the recorded one (to the cycle)."""
        self._check_integration(self.cycles_for_ns(ns), f"{ns / 1000:g} us")
        return super().set_integration_ns(ns)

    def write_register(self, address: int, value: int) -> None:
        """Write a register; INTEGRATION_CYCLES takes only the recorded time."""
        if address == Register.INTEGRATION_CYCLES:
            self._check_integration(value, f"{value} cycles")
        super().write_register(address, value)

    def _check_integration(self, cycles: int, asked: str) -> None:
        if cycles not in self._cycles:
            self._check_idle("SET_INTEGRATION")
            raise Refusal(
                ErrorCode.OUT_OF_RANGE,
                f"integration time {asked} is not the recording's ({self.recording.integration_text()}); "
                "a replay cannot expose anew: use the recorded time",
            )

    def start_exposure(self) -> Exposure:
        """Trigger the exposure of the recorded frame that matches the settings."""
        self._check_idle("TRIGGER")
        if self.pll is None:
            raise Refusal(ErrorCode.NOT_CONFIGURED, "no frequency set since power-on; send SET_FREQUENCY first")
        recording = self.recording
        if self.window() != recording.roi:
            wanted = "the whole sensor" if recording.roi is None else "the window x0:x1,y0:y1 = {}:{},{}:{}".format(
                *recording.roi
            )
            raise Refusal(ErrorCode.OUT_OF_RANGE, f"the recording covers {wanted} only; read out that window")
        if self.buckets != recording.buckets:
            raise Refusal(
                ErrorCode.OUT_OF_RANGE, f"the recording has {recording.buckets}-bucket frames; set that bucket count"
            )
        key = (self.frequency_index, self.integration_cycles, self.phase_shift_steps)
        slots = self._frames.get(key)
        if not slots:
            shifts = sorted({
                k[2] for k in self._frames if k[0] == self.frequency_index and k[1] == self.integration_cycles
            })
            raise Refusal(
                ErrorCode.OUT_OF_RANGE,
                f"the recording has no frame at n={self.frequency_index} with phase shift "
                f"{self.phase_shift_steps} steps (recorded: {', '.join(map(str, shifts))})",
            )
        slot = slots[self._played[key] % len(slots)]
        self._played[key] += 1
        exposure = super().start_exposure()
        self.sensor.assign(exposure, slot)  # type: ignore[attr-defined]
        self._slot = slot
        return exposure

    def temperature_mc(self) -> int:
        """The recorded temperature of the latest frame triggered (before any: the board's model)."""
        if self._slot is not None:
            celsius = float(self.recording.temperature_c[self._slot])
            if math.isfinite(celsius):
                return round(celsius * 1000.0)
        return super().temperature_mc()


def make_replay_board(path: str | Path, options: dict[str, str] | None = None, *, url: str | None = None) -> Board:
    """Build the board that plays back the sweep file at ``path``.

    Parameters
    ----------
    path : path-like
        A sweep file.
    options : dict of str to str, optional
        ``realtime``: ``0`` (default: a simulated clock, frames come as fast as the
        host reads them) or ``1`` (each exposure takes its recorded integration time).
    url : str, optional
        The URL the file was named by, for messages.

    Returns
    -------
    Board

    Raises
    ------
    DeviceNotFound
        If the file does not exist.
    ConfigError
        If it is not a sweep file, holds no frame, or an option is unknown or bad.
    """
    where = url or f"replay://{path}"
    options = dict(options or {})
    unknown = sorted(set(options) - set(REPLAY_OPTIONS))
    if unknown:
        raise ConfigError(f"{where}: unknown replay option(s) {unknown}; valid: {', '.join(REPLAY_OPTIONS)}")
    realtime = options.get("realtime", "0").strip()
    if realtime not in ("0", "1"):
        raise ConfigError(f"{where}: replay option realtime={realtime!r}: expected 0 or 1")
    recording = load_recording(Path(os.path.expanduser(str(path))), url=where)
    device = recording.device
    serial = str(device.get("serial_number") or FALLBACK_SERIAL)
    if not (serial.isascii() and 1 <= len(serial) <= SERIAL_NUMBER_BYTES):
        serial = FALLBACK_SERIAL
    clock: Clock = RealTimeClock() if realtime == "1" else SimulatedClock()
    return Board(
        ReplaySensor(recording),
        clock=clock,
        serial_number=serial,
        firmware_version=_firmware(device.get("firmware_version")),
        reference_clock_hz=recording.reference_clock_hz,
        emulator=recording.emulator,
        core=functools.partial(ReplayCore, recording=recording),
    )


def _recorded_lens(device: object) -> Lens | None:
    lens = device.get("lens") if isinstance(device, dict) else None
    try:
        return Lens.model_validate(lens) if isinstance(lens, dict) else None
    except ValueError:  # a damaged record: the board then reports the default lens
        return None


def _firmware(text: object) -> tuple[int, int, int]:
    from mpitof.emulator.board import FIRMWARE_VERSION

    try:
        parts = tuple(int(p) for p in str(text).split("."))
    except ValueError:
        return FIRMWARE_VERSION
    if len(parts) != 3 or not all(0 <= p <= 255 for p in parts):
        return FIRMWARE_VERSION
    return (parts[0], parts[1], parts[2])


def _positive_int(value: object, default: int) -> int:
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return default
    return round(number) if math.isfinite(number) and number >= 1 else default


def _ranges(values: list[int]) -> str:
    parts: list[str] = []
    start = prev = None
    for v in values:
        if start is None:
            start = prev = v
        elif v == prev + 1:  # type: ignore[operator]
            prev = v
        else:
            parts.append(f"{start}" if start == prev else f"{start}..{prev}")
            start = prev = v
    if start is not None:
        parts.append(f"{start}" if start == prev else f"{start}..{prev}")
    return ", ".join(parts)


def _cut(text: str) -> str:
    """``text`` cut to fit an ERROR reply's message (240 bytes), ending in ``...``."""
    return text if len(text) <= _MAX_LISTED + 60 else text[: _MAX_LISTED + 56] + " ..."


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())
