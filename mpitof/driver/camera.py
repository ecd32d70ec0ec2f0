"""The camera driver: settings, exposures and frame readout over any transport.

:class:`Camera` speaks the wire protocol (:mod:`mpitof.protocol`,
``docs/protocol.md``) over a :class:`~mpitof.driver.transports.base.Transport` it is
given and never builds.  It validates every setting against the board's identity
before writing anything, retries what the link damages, resynchronises after
garbage, re-opens a link that failed, notices a board that reset, and re-takes
frames the board lost, so that every frame it hands out is intact and no frame is
silently dropped.

Recovery, in the order it is tried:

1. a reply that times out, fails its CRC or is reported damaged by the board
   (``BAD_CRC``): the request is sent again unchanged, with the same sequence
   number, up to ``retries`` times; the board answers a retransmitted
   state-changing request from its reply cache, so nothing runs twice;
2. a reply with an old sequence number (a late answer to an earlier attempt): dropped;
3. a link that fails (``TransportError``, e.g. a USB unplug): ``transport.reconnect()``
   with exponential backoff, then the request again, then IDENTIFY to check it is
   the same board and whether it reset;
4. a board that reset (new boot identifier, ``NO_SUCH_FRAME``, ``NOT_CONFIGURED``):
   the settings are programmed again and every exposure not yet read is taken again;
5. nothing works within the budget: a typed error that says what was lost.
"""

from __future__ import annotations

import math
import numbers
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from pydantic import ValidationError

from mpitof import errors
from mpitof.driver.models import BoardStatus, CameraInfo, Frame, Stats
from mpitof.driver.transports.base import Transport
from mpitof.printable import printable
from mpitof.protocol import (
    MAX_SEQ,
    MAX_STATUS_WAIT_US,
    PROTOCOL_VERSION,
    BoardFlag,
    BoardState,
    ChunkReply,
    ChunkRequest,
    DamagedPacket,
    Decoder,
    ErrorCode,
    ErrorReply,
    FrameAssembler,
    FrameHeader,
    FrameRequest,
    IdentifyReply,
    Packet,
    PacketType,
    RegisterAddress,
    RegisterValue,
    SetFrequencyReply,
    SetFrequencyRequest,
    SetIntegrationReply,
    SetIntegrationRequest,
    StatusFlag,
    StatusReply,
    StatusRequest,
    TriggerReply,
    encode_packet,
    reply_type,
)

#: Default time to wait for a reply, seconds (a long-polling STATUS adds its wait).
DEFAULT_TIMEOUT_S = 1.0
#: Default number of times a request is sent again before giving up.
DEFAULT_RETRIES = 5
#: Default time allowed to re-open a failed link, seconds.
DEFAULT_RECONNECT_TIMEOUT_S = 10.0
#: Default first pause between reconnection attempts, seconds (it doubles, up to 1 s).
DEFAULT_BACKOFF_S = 0.05
#: Longest pause between reconnection attempts, seconds.
_MAX_BACKOFF_S = 1.0
#: A read-back modulation frequency further than this from n * f0 is refused,
#: parts per million (docs/protocol.md, section 9: the PLL lands within 62 ppm).
PLL_TOLERANCE_PPM = 100.0
#: Sensor temperatures outside this range, degrees Celsius, are not readings.
TEMPERATURE_RANGE_C = (-60.0, 150.0)

_T = TypeVar("_T")


class _BoardReset(Exception):
    """The board power-cycled: its boot identifier changed or it forgot its settings."""

    def __init__(self, reason: str, boot_id: int | None = None):
        super().__init__(reason)
        self.boot_id = boot_id


class _FrameGone(Exception):
    """The board no longer holds a frame it took, without having reset."""


class _Garbled(Exception):
    """A reply to the current request arrived damaged (or the board saw our request damaged)."""


@dataclass(frozen=True)
class _Shot:
    """An exposure the board started for us."""

    index: int
    frame_counter: int
    integration_cycles: int
    exposure_us: float
    frequency_hz: float
    start_time_us: int


class Camera:
    """A multi-frequency ToF camera (the board or its emulator) behind a transport.

    Parameters
    ----------
    transport : Transport
        An open byte link to the board; the camera owns it from now on and closes it
        in :meth:`close`.
    timeout_s : float, optional
        Time to wait for each reply, seconds, in (0, 60].
    retries : int, optional
        Times a request is sent again after a timeout or a damaged reply, and times a
        lost frame is taken again, 0..100.
    reconnect_timeout_s : float, optional
        Time allowed to re-open a failed link, seconds, in [0, 600].
    backoff_s : float, optional
        First pause between reconnection attempts, seconds, in (0, 10]; it doubles
        up to 1 s.
    first_seq : int, optional
        Sequence number of the first request, 0..65535.

    Notes
    -----
    Opening the camera sends IDENTIFY and nothing else: the board keeps whatever
    settings it has until one is set.  A camera is not thread-safe; use it from one
    thread at a time.

    Raises
    ------
    SettingError
        If a parameter is outside its range.
    IncompatibleFirmware
        If the board speaks another major protocol version.
    BoardNotResponding
        If IDENTIFY gets no valid reply.
    TransportError, ProtocolError
        If the link fails or the replies stay garbled.
    """

    def __init__(
        self,
        transport: Transport,
        *,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        retries: int = DEFAULT_RETRIES,
        reconnect_timeout_s: float = DEFAULT_RECONNECT_TIMEOUT_S,
        backoff_s: float = DEFAULT_BACKOFF_S,
        first_seq: int = 1,
    ):
        _check_number("timeout_s", timeout_s, 0.0, 60.0, low_open=True)
        _check_number("reconnect_timeout_s", reconnect_timeout_s, 0.0, 600.0)
        _check_number("backoff_s", backoff_s, 0.0, 10.0, low_open=True)
        if isinstance(retries, bool) or not isinstance(retries, numbers.Integral) or not 0 <= retries <= 100:
            raise errors.SettingError(f"retries must be an integer in 0..100, got {retries!r}")
        if isinstance(first_seq, bool) or not isinstance(first_seq, numbers.Integral) or not 0 <= first_seq <= MAX_SEQ:
            raise errors.SettingError(f"first_seq must be an integer in 0..{MAX_SEQ}, got {first_seq!r}")
        self._transport = transport
        self._timeout_s = float(timeout_s)
        self._retries = int(retries)
        self._reconnect_timeout_s = float(reconnect_timeout_s)
        self._backoff_s = float(backoff_s)
        self._seq = (int(first_seq) - 1) & MAX_SEQ
        self._decoder = Decoder()
        self._n: dict[str, int] = dict.fromkeys(Stats.model_fields, 0)
        self._closed = False
        self._needs_identify = False
        self._integration_us: float | None = None
        self._integration_cycles: int | None = None
        self._frequency_index: int | None = None
        self._frequency_hz = math.nan
        self._info = self._identify()
        self._boot_id = self._info.boot_id

    # -- identity, counters, life cycle ------------------------------------------------

    @property
    def info(self) -> CameraInfo:
        """The board's identity and limits (from IDENTIFY)."""
        return self._info

    @property
    def stats(self) -> Stats:
        """A snapshot of the session's counters."""
        counts = dict(self._n)
        counts["resyncs"] = self._decoder.resyncs
        counts["skipped_bytes"] = self._decoder.skipped_bytes
        return Stats(**counts)

    @property
    def url(self) -> str:
        """The URL of the transport."""
        return self._transport.url

    @property
    def transport(self) -> Transport:
        """The transport the camera talks through."""
        return self._transport

    def device_metadata(self) -> dict[str, Any]:
        """What a sweep file records about the device.

        Returns
        -------
        dict
            ``url``, ``serial_number``, ``firmware_version``, ``protocol_version``,
            ``source`` (``"emulator"`` or ``"hardware"``, from IDENTIFY's EMULATOR
            flag), ``base_frequency_hz``, ``reference_clock_hz``, ``boot_id``.
        """
        info = self._info
        return {
            "url": self.url,
            "serial_number": info.serial_number,
            "firmware_version": info.firmware_version,
            "protocol_version": info.protocol_version,
            "source": "emulator" if info.is_emulator else "hardware",
            "base_frequency_hz": info.base_frequency_hz,
            "reference_clock_hz": info.reference_clock_hz,
            "boot_id": self._boot_id,
        }

    def close(self) -> None:
        """Close the transport.  Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._transport.close()

    def __enter__(self) -> Camera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"<Camera {self._info.serial_number} at {self.url} ({state})>"

    # -- settings ----------------------------------------------------------------------

    def set_frequency(self, index: int) -> float:
        """Program modulation frequency ``index * f0``.

        Parameters
        ----------
        index : int
            Frequency index n, ``info.min_frequency_index..info.max_frequency_index``.

        Returns
        -------
        float
            The frequency the board synthesized, Hz (slightly off ``n * f0``).

        Raises
        ------
        SettingError
            If ``index`` is not an integer in the board's range (nothing is sent).
        DeviceError
            If the board cannot be reached or refuses.
        """
        self._check_open()
        n = self._check_index(index)
        return self._run(lambda: self._apply_frequency(n))

    def set_integration_time(self, us: float) -> float:
        """Program the integration time.

        Parameters
        ----------
        us : float
            Microseconds, ``info.min_integration_time_us..info.max_integration_time_us``.

        Returns
        -------
        float
            The integration time applied, microseconds: the request rounded to the
            board's timer (reference-clock cycles).

        Raises
        ------
        SettingError
            If ``us`` is not a number in the board's range (nothing is sent).
        DeviceError
            If the board cannot be reached or refuses.
        """
        self._check_open()
        t = self._check_integration(us)
        return self._run(lambda: self._apply_integration(t))

    def reprogram(self) -> None:
        """Identify the board again and re-apply the settings made through this camera.

        The driver does this by itself after a reconnect or a board reset; call it
        after anything else may have changed the board (another program, a manual
        power cycle).

        Raises
        ------
        DeviceError
            If a different board answers, or the board cannot be reached.
        """
        self._check_open()
        self._run(self._reprogram)

    # -- frames ------------------------------------------------------------------------

    def capture_frame(self, index: int, integration_time_us: float | None = None) -> Frame:
        """Expose and read out one frame.

        Parameters
        ----------
        index : int
            Frequency index n (see :meth:`set_frequency`).
        integration_time_us : float, optional
            Integration time (see :meth:`set_integration_time`); default: the
            current setting.

        Returns
        -------
        Frame

        Raises
        ------
        SettingError
            If a setting is out of range (nothing is sent).
        FrameLostError
            If the frame could not be recovered intact.
        DeviceError
            If the board cannot be reached.
        """
        stream = self.frames([index], integration_time_us)
        try:
            return next(stream)
        finally:
            stream.close()

    def frames(
        self, indices: Iterable[int], integration_time_us: float | None = None
    ) -> Iterator[Frame]:
        """Capture one frame per frequency index, in order.

        While frame ``k`` is read out the board already exposes frame ``k + 1`` (the
        board keeps its last completed frames, so the readout of one overlaps the
        exposure of the next).

        Parameters
        ----------
        indices : iterable of int
            Frequency indices, each in the board's range; checked all at once, before
            anything is sent.
        integration_time_us : float, optional
            Integration time for every frame; default: the current setting.

        Yields
        ------
        Frame
            In the order of ``indices``, each exactly once.

        Raises
        ------
        SettingError
            If an index or the integration time is out of range (nothing is sent).
        FrameLostError
            If a frame could not be recovered intact within the budget (replies stayed
            damaged or absent, the link stayed down, the board kept resetting); the
            message names the frame's index and how many frames came before it, and
            the underlying error is chained as ``__cause__``.
        BoardError
            If the board refuses a request outright.
        """
        self._check_open()
        plan = [self._check_index(n) for n in indices]
        t = None if integration_time_us is None else self._check_integration(integration_time_us)
        return self._frame_stream(plan, t)

    def sweep(self, frequencies: Any = 77, integration_time_us: float | None = None, **kwargs: Any):
        """Capture a sweep (see :func:`mpitof.capture.sweep.camera_sweep`)."""
        from mpitof.capture.sweep import camera_sweep

        return camera_sweep(self, frequencies, integration_time_us, **kwargs)

    # -- low-level access ----------------------------------------------------------------

    def status(self) -> BoardStatus:
        """Ask the board for its status (at once, without waiting).

        Raises
        ------
        DeviceError
            If the board cannot be reached.
        """
        self._check_open()
        reply = self._run(lambda: self._status(0))
        flags = [f.name for f in StatusFlag if reply.flags & f and f.name]
        try:
            state = BoardState(reply.state).name.lower()
        except ValueError:
            state = f"unknown ({reply.state})"
        return BoardStatus(
            state=state,
            flags=flags,
            last_frame_counter=reply.last_frame_counter,
            exposing_frame_counter=reply.exposing_frame_counter,
            remaining_s=reply.remaining_us * 1e-6,
            temperature_c=reply.temperature_mc / 1000.0,
            uptime_s=reply.uptime_us * 1e-6,
            boot_id=reply.boot_id,
        )

    def read_register(self, address: int) -> int:
        """Read a 32-bit register (addresses in ``docs/protocol.md``).

        Raises
        ------
        SettingError
            If ``address`` is not in 0..65535.
        BoardError
            If the board has no such register.
        """
        self._check_open()
        _check_uint("register address", address, 0xFFFF)
        reply = self._run(
            lambda: self._transact(PacketType.READ_REG, RegisterAddress(address).pack(), RegisterValue)
        )
        return reply.value

    def write_register(self, address: int, value: int) -> int:
        """Write a 32-bit register; return the value read back.

        Settings have their own methods; this is for diagnostics (``SCRATCH``,
        ``CONTROL``).

        Raises
        ------
        SettingError
            If ``address`` is not in 0..65535 or ``value`` not in 0..2**32-1.
        BoardError
            If the register does not exist, is read-only or refuses the value.
        """
        self._check_open()
        _check_uint("register address", address, 0xFFFF)
        _check_uint("register value", value, 0xFFFFFFFF)
        payload = RegisterValue(address, value).pack()
        reply = self._run(lambda: self._command(PacketType.WRITE_REG, payload, RegisterValue))
        return reply.value

    # -- validation (public side) --------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise errors.DeviceError(f"{self.url}: the camera is closed")

    def _check_index(self, index: Any) -> int:
        if isinstance(index, bool) or not isinstance(index, numbers.Integral):
            raise errors.SettingError(f"frequency index must be an integer, got {index!r}")
        lo, hi = self._info.min_frequency_index, self._info.max_frequency_index
        if not lo <= index <= hi:
            raise errors.SettingError(
                f"frequency index {index} is outside the board's range {lo}..{hi}"
            )
        return int(index)

    def _check_integration(self, us: Any) -> float:
        if isinstance(us, bool) or not isinstance(us, numbers.Real):
            raise errors.SettingError(f"integration time must be a number of microseconds, got {us!r}")
        lo, hi = self._info.min_integration_time_us, self._info.max_integration_time_us
        value = float(us)
        if not (math.isfinite(value) and lo <= value <= hi):
            raise errors.SettingError(
                f"integration time {value:g} us is outside the board's range {lo:g}..{hi:g} us"
            )
        return value

    # -- recovery ------------------------------------------------------------------------

    def _run(self, action: Callable[[], _T]) -> _T:
        """Run ``action``; after a board reset, re-program and run it again."""
        lost: _BoardReset | _FrameGone | None = None
        for _ in range(self._retries + 1):
            try:
                if lost is not None:
                    self._recover(lost)
                return action()
            except (_BoardReset, _FrameGone) as exc:
                lost = exc
        raise errors.DeviceError(f"{self.url}: the board kept resetting ({lost})")

    def _recover(self, lost: _BoardReset | _FrameGone) -> None:
        if isinstance(lost, _BoardReset):
            self._n["board_resets"] += 1
            self._frequency_index = None
            self._info = self._identify()
            self._boot_id = self._info.boot_id
            if self._integration_us is not None:
                self._apply_integration(self._integration_us)

    def _reprogram(self) -> None:
        info = self._identify()
        if info.serial_number != self._info.serial_number:
            raise errors.DeviceError(
                f"{self.url}: board {info.serial_number} answered instead of {self._info.serial_number}"
            )
        self._info = info
        self._boot_id = info.boot_id
        if self._integration_us is not None:
            self._apply_integration(self._integration_us)
        if self._frequency_index is not None:
            self._apply_frequency(self._frequency_index)

    def _check_identity(self) -> None:
        """After a reconnect: the same board?  Did it reset?"""
        info = self._identify()
        if info.serial_number != self._info.serial_number:
            raise errors.DeviceError(
                f"{self.url}: after reconnecting, board {info.serial_number} answered "
                f"instead of {self._info.serial_number}"
            )
        self._info = info
        if info.boot_id != self._boot_id:
            raise _BoardReset("the board reset while the link was down", info.boot_id)

    def _reconnect(self, cause: Exception) -> None:
        delay = self._backoff_s
        give_up = time.monotonic() + self._reconnect_timeout_s
        while True:
            try:
                self._transport.reconnect()
                break
            except errors.DevicePermissionError:
                raise
            except (errors.DeviceNotFound, errors.TransportError) as exc:
                if time.monotonic() + delay > give_up:
                    raise errors.TransportError(
                        f"{self.url}: the link failed ({cause}) and could not be re-opened "
                        f"within {self._reconnect_timeout_s:g} s: {exc}"
                    ) from exc
                time.sleep(delay)
                delay = min(2.0 * delay, _MAX_BACKOFF_S)
        self._n["reconnects"] += 1
        self._decoder.clear()
        self._needs_identify = True

    # -- requests ----------------------------------------------------------------------

    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & MAX_SEQ
        return self._seq

    def _transact(
        self, ptype: PacketType, payload: bytes = b"", parse: Any = None, *, wait_s: float = 0.0
    ) -> Any:
        """Send one request and return its parsed reply, retrying what the link damages.

        Raises BoardError for an ERROR reply (other than BAD_CRC, which is retried).
        """
        seq = self._next_seq()
        request = encode_packet(ptype, seq, payload)
        expected = reply_type(ptype)
        timeout_s = self._timeout_s + wait_s
        attempts = 0
        while True:
            attempts += 1
            try:
                self._transport.write(request)
                packet = self._receive(seq, expected, timeout_s)
                if packet.type == PacketType.ERROR:
                    self._raise_refusal(ptype, packet)
                result = parse.unpack(packet.payload) if parse is not None else packet
            except (errors.BoardError, errors.IncompatibleFirmware):
                raise
            except errors.TransportTimeout as exc:
                self._n["timeouts"] += 1
                kind, problem = "timeout", exc
            except _Garbled as exc:
                self._n["crc_errors"] += 1
                kind, problem = "garbled", exc
            except errors.ProtocolError as exc:
                kind, problem = "garbled", exc
            except errors.TransportError as exc:
                kind, problem = "link", exc
                self._reconnect(exc)
            else:
                if self._needs_identify and ptype != PacketType.IDENTIFY:
                    self._needs_identify = False
                    self._check_identity()
                return result
            if attempts > self._retries:
                what = f"{self.url}: {ptype.name} (seq {seq}) failed {attempts} times; last: {problem}"
                if kind == "timeout":
                    raise errors.BoardNotResponding(f"{what} (the board does not answer)")
                if kind == "garbled":
                    raise errors.ProtocolError(f"{what} (every reply was damaged)")
                raise errors.TransportError(what)
            self._n["retries"] += 1
            self._flush_input()

    def _receive(self, seq: int, expected: int, timeout_s: float) -> Packet:
        deadline = time.monotonic() + timeout_s
        decoder = self._decoder
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise errors.TransportTimeout(f"{self.url}: no reply within {timeout_s:.3g} s")
            data = self._transport.read_exact(decoder.bytes_needed(), remaining)
            for item in decoder.feed(data):
                if isinstance(item, DamagedPacket):
                    if item.header.seq == seq:
                        raise _Garbled(f"reply {item.header.seq} failed its CRC-32")
                    continue
                if item.seq != seq or item.type not in (expected, PacketType.ERROR):
                    self._n["stale_replies"] += 1
                    continue
                if item.version != PROTOCOL_VERSION:
                    raise errors.IncompatibleFirmware(
                        f"{self.url}: the board speaks protocol version {item.version}; "
                        f"this driver speaks version {PROTOCOL_VERSION}"
                    )
                return item

    def _raise_refusal(self, ptype: PacketType, packet: Packet) -> None:
        refusal = ErrorReply.unpack(packet.payload)
        if refusal.code == ErrorCode.BAD_CRC:
            raise _Garbled("the board received the request damaged")
        if refusal.code == ErrorCode.BAD_VERSION:
            raise errors.IncompatibleFirmware(
                f"{self.url}: the board refuses protocol version {PROTOCOL_VERSION}: "
                f"{printable(refusal.message) or 'BAD_VERSION'}"
            )
        raise errors.BoardError(
            f"{self.url}: the board refused {ptype.name}: {printable(refusal.describe())}", code=refusal.code
        )

    def _flush_input(self) -> None:
        try:
            self._transport.discard_input()
        except errors.TransportError:
            pass
        self._decoder.clear()

    def _command(self, ptype: PacketType, payload: bytes, parse: Any) -> Any:
        """A state-changing request: while the board is BUSY exposing, wait and repeat."""
        for _ in range(self._retries + 1):
            try:
                return self._transact(ptype, payload, parse)
            except errors.BoardError as exc:
                if exc.code != ErrorCode.BUSY:
                    raise
                self._wait_idle()
        return self._transact(ptype, payload, parse)

    # -- protocol steps ----------------------------------------------------------------

    def _identify(self) -> CameraInfo:
        reply: IdentifyReply = self._transact(PacketType.IDENTIFY, b"", IdentifyReply)
        if reply.protocol_major != PROTOCOL_VERSION:
            raise errors.IncompatibleFirmware(
                f"{self.url}: the board speaks protocol {reply.protocol_major}."
                f"{reply.protocol_minor}; this driver speaks {PROTOCOL_VERSION}.x"
            )
        fw = reply.firmware_version
        try:
            info = CameraInfo(
                serial_number=printable(reply.serial_number),
                firmware_version=f"{fw >> 16 & 0xFF}.{fw >> 8 & 0xFF}.{fw & 0xFF}",
                protocol_version=f"{reply.protocol_major}.{reply.protocol_minor}",
                is_emulator=bool(reply.flags & BoardFlag.EMULATOR),
                width=reply.sensor_width,
                height=reply.sensor_height,
                buckets=reply.buckets,
                adc_bits=reply.adc_bits,
                base_frequency_hz=float(reply.base_frequency_hz),
                min_frequency_index=reply.min_frequency_index,
                max_frequency_index=reply.max_frequency_index,
                min_integration_time_us=float(reply.min_integration_time_us),
                max_integration_time_us=float(reply.max_integration_time_us),
                reference_clock_hz=float(reply.reference_clock_hz),
                chunk_size_bytes=reply.chunk_size_bytes,
                frame_buffer_depth=reply.frame_buffer_depth,
                boot_id=reply.boot_id,
            )
        except ValidationError as exc:
            raise errors.ImplausibleReply(
                f"{self.url}: IDENTIFY reply makes no sense: {_first_problem(exc)}"
            ) from None
        for low, high in (
            ("min_frequency_index", "max_frequency_index"),
            ("min_integration_time_us", "max_integration_time_us"),
        ):
            if getattr(info, low) > getattr(info, high):
                raise errors.ImplausibleReply(
                    f"{self.url}: IDENTIFY reply makes no sense: {low} {getattr(info, low):g} is above "
                    f"{high} {getattr(info, high):g}"
                )
        if info.min_frequency_index < 1:
            raise errors.ImplausibleReply(
                f"{self.url}: IDENTIFY reply makes no sense: min_frequency_index is 0 (indices start at 1)"
            )
        return info

    def _apply_frequency(self, index: int) -> float:
        reply: SetFrequencyReply = self._command(
            PacketType.SET_FREQUENCY, SetFrequencyRequest(index).pack(), SetFrequencyReply
        )
        self._check_boot(reply.boot_id)
        if reply.frequency_index != index:
            raise errors.ProtocolError(
                f"{self.url}: asked for frequency index {index}, the board set {reply.frequency_index}"
            )
        self._check_frequency("SET_FREQUENCY frequency_hz", index, reply.frequency_hz)
        ref = int(self._info.reference_clock_hz)
        if not (reply.pll_m and reply.pll_n and reply.pll_c):
            raise errors.ImplausibleReply(
                f"{self.url}: SET_FREQUENCY reply has PLL M/N/C {reply.pll_m}/{reply.pll_n}/{reply.pll_c}; "
                "none may be 0"
            )
        synthesized = (ref * reply.pll_m) / (reply.pll_n * reply.pll_c)
        if not math.isclose(synthesized, reply.frequency_hz, rel_tol=1e-9):
            raise errors.ImplausibleReply(
                f"{self.url}: PLL M/N/C {reply.pll_m}/{reply.pll_n}/{reply.pll_c} give "
                f"{synthesized} Hz but the board reports {reply.frequency_hz} Hz"
            )
        self._frequency_index = index
        self._frequency_hz = reply.frequency_hz
        return reply.frequency_hz

    def _check_frequency(self, field: str, index: int, frequency_hz: float) -> None:
        """A read-back frequency must be finite and within the PLL's tolerance of n * f0."""
        nominal = index * self._info.base_frequency_hz
        off_ppm = abs(frequency_hz - nominal) / nominal * 1e6 if math.isfinite(frequency_hz) else math.inf
        if not off_ppm <= PLL_TOLERANCE_PPM:
            raise errors.ImplausibleReply(
                f"{self.url}: the board reports {field} = {frequency_hz!r} Hz for index {index}; "
                f"n*f0 is {nominal:.1f} Hz and the PLL lands within {PLL_TOLERANCE_PPM:g} ppm of it"
            )

    def _check_integration_readback(self, field: str, cycles: int, us: float) -> None:
        """A read-back integration time must be the timer's cycles in microseconds."""
        expected = cycles * 1e6 / self._info.reference_clock_hz
        if not (math.isfinite(us) and math.isclose(us, expected, rel_tol=1e-9, abs_tol=1e-9)):
            raise errors.ImplausibleReply(
                f"{self.url}: the board reports {field} = {us!r} us, but {cycles} cycles of its "
                f"{self._info.reference_clock_hz:g} Hz clock are {expected:g} us"
            )

    def _check_temperature(self, field: str, millidegrees: int) -> float:
        celsius = millidegrees / 1000.0
        lo, hi = TEMPERATURE_RANGE_C
        if not lo <= celsius <= hi:
            raise errors.ImplausibleReply(
                f"{self.url}: the board reports {field} = {celsius:g} degrees C; "
                f"a sensor reading lies in {lo:g}..{hi:g}"
            )
        return celsius

    def _apply_integration(self, us: float) -> float:
        ns = round(us * 1000.0)
        reply: SetIntegrationReply = self._command(
            PacketType.SET_INTEGRATION, SetIntegrationRequest(ns).pack(), SetIntegrationReply
        )
        self._check_boot(reply.boot_id)
        wanted = (ns * int(self._info.reference_clock_hz) + 500_000_000) // 1_000_000_000
        if abs(reply.integration_cycles - wanted) > 1:
            raise errors.ImplausibleReply(
                f"{self.url}: asked for {us:g} us ({wanted} cycles), the board set "
                f"{reply.integration_cycles} cycles"
            )
        self._check_integration_readback(
            "SET_INTEGRATION integration_time_us", reply.integration_cycles, reply.integration_time_us
        )
        self._integration_us = us
        self._integration_cycles = reply.integration_cycles
        return reply.integration_time_us

    def _status(self, wait_us: int) -> StatusReply:
        wait_us = max(0, min(int(wait_us), MAX_STATUS_WAIT_US))
        reply: StatusReply = self._transact(
            PacketType.STATUS, StatusRequest(wait_us).pack(), StatusReply, wait_s=wait_us * 1e-6
        )
        self._check_boot(reply.boot_id)
        self._check_temperature("STATUS temperature", reply.temperature_mc)
        return reply

    def _check_boot(self, boot_id: int) -> None:
        if boot_id != self._boot_id:
            raise _BoardReset(f"boot id changed from 0x{self._boot_id:08X} to 0x{boot_id:08X}", boot_id)

    def _wait_idle(self) -> None:
        """Wait until no exposure runs on the board."""
        limit = time.monotonic() + MAX_STATUS_WAIT_US * 1e-6 + 4 * self._timeout_s
        while True:
            reply = self._status(MAX_STATUS_WAIT_US)
            if reply.exposing_frame_counter == 0:
                return
            if time.monotonic() > limit:
                raise errors.BoardNotResponding(
                    f"{self.url}: frame {reply.exposing_frame_counter} is still exposing"
                )

    def _shoot(self, index: int) -> _Shot:
        self._apply_frequency(index)
        try:
            reply: TriggerReply = self._command(PacketType.TRIGGER, b"", TriggerReply)
        except errors.BoardError as exc:
            if exc.code == ErrorCode.NOT_CONFIGURED:
                raise _BoardReset("the board forgot its frequency (NOT_CONFIGURED)") from exc
            raise
        self._check_boot(reply.boot_id)
        if reply.frequency_index != index:
            raise errors.ProtocolError(
                f"{self.url}: triggered at frequency index {index}, the board exposes "
                f"{reply.frequency_index}"
            )
        if self._integration_cycles is not None and reply.integration_cycles != self._integration_cycles:
            raise errors.ProtocolError(
                f"{self.url}: the board exposes {reply.integration_cycles} cycles, "
                f"the driver set {self._integration_cycles}"
            )
        exposure_us = reply.integration_cycles * 1e6 / self._info.reference_clock_hz
        return _Shot(
            index, reply.frame_counter, reply.integration_cycles, exposure_us, self._frequency_hz, reply.start_time_us
        )

    def _wait_complete(self, shot: _Shot) -> None:
        limit = time.monotonic() + shot.exposure_us * 1e-6 + 4 * self._timeout_s + 1.0
        wait_us = math.ceil(shot.exposure_us) + 1000
        while True:
            reply = self._status(wait_us)
            if reply.exposing_frame_counter == shot.frame_counter:
                if time.monotonic() > limit:
                    raise errors.BoardNotResponding(
                        f"{self.url}: frame {shot.frame_counter} (index {shot.index}) did not "
                        f"complete within {shot.exposure_us * 1e-6 + 4 * self._timeout_s + 1.0:.3g} s"
                    )
                wait_us = reply.remaining_us + 1000
                continue
            if reply.last_frame_counter >= shot.frame_counter:
                return
            raise _FrameGone(
                f"the board neither exposes nor holds frame {shot.frame_counter} "
                f"(last completed {reply.last_frame_counter})"
            )

    def _explain_missing(self, shot: _Shot, exc: errors.BoardError) -> _BoardReset | _FrameGone:
        self._status(0)  # raises _BoardReset if the boot id changed
        return _FrameGone(f"frame {shot.frame_counter} left the board's buffer: {exc}")

    def _read_frame(self, shot: _Shot) -> Frame:
        fc = shot.frame_counter
        try:
            header: FrameHeader = self._transact(
                PacketType.READ_FRAME_HEADER, FrameRequest(fc).pack(), FrameHeader
            )
        except errors.BoardError as exc:
            if exc.code != ErrorCode.NO_SUCH_FRAME:
                raise
            raise self._explain_missing(shot, exc) from exc
        if header.boot_id != self._boot_id:
            raise _BoardReset(f"frame {fc} comes from another power-on", header.boot_id)
        self._check_header(shot, header)
        data = None
        for _ in range(self._retries + 1):
            assembler = FrameAssembler(header)
            for index in range(header.chunk_count):
                assembler.add(self._read_chunk(shot, index))
            try:
                data = assembler.result()
                break
            except errors.ProtocolError:
                self._n["crc_errors"] += 1
                self._n["retries"] += 1
        if data is None:
            raise errors.FrameLostError(
                f"{self.url}: frame {fc} (frequency index {shot.index}) failed its frame CRC "
                f"on {self._retries + 1} readouts"
            )
        buckets = np.frombuffer(data, dtype="<u2").astype(np.uint16, copy=False)
        return Frame(
            buckets=buckets.reshape(header.buckets, header.height, header.width),
            frequency_index=header.frequency_index,
            frequency_hz=header.frequency_hz,
            integration_time_us=header.integration_time_us,
            frame_counter=fc,
            timestamp_s=header.timestamp_us * 1e-6,
            temperature_c=header.temperature_mc / 1000.0,  # checked with the header
        )

    def _check_header(self, shot: _Shot, header: FrameHeader) -> None:
        info = self._info
        expected = (shot.frame_counter, shot.index, shot.integration_cycles, info.width, info.height, info.buckets, 2)
        got = (
            header.frame_counter,
            header.frequency_index,
            header.integration_cycles,
            header.width,
            header.height,
            header.buckets,
            header.bytes_per_sample,
        )
        if got != expected:
            raise errors.ProtocolError(
                f"{self.url}: frame header (counter, index, cycles, width, height, buckets, "
                f"bytes/sample) = {got}, expected {expected}"
            )
        # The values stored with the frame: each must be the one the board reported
        # when the exposure was set up.
        self._check_frequency("frame header frequency_hz", shot.index, header.frequency_hz)
        if header.frequency_hz != shot.frequency_hz:
            raise errors.ImplausibleReply(
                f"{self.url}: frame {shot.frame_counter} header says frequency_hz = {header.frequency_hz!r} Hz, "
                f"but the board set {shot.frequency_hz!r} Hz for it"
            )
        self._check_integration_readback(
            "frame header integration_time_us", header.integration_cycles, header.integration_time_us
        )
        if header.timestamp_us != shot.start_time_us:
            raise errors.ImplausibleReply(
                f"{self.url}: frame {shot.frame_counter} header says it started at {header.timestamp_us} us, "
                f"but the board started it at {shot.start_time_us} us"
            )
        self._check_temperature("frame header temperature", header.temperature_mc)

    def _read_chunk(self, shot: _Shot, index: int) -> ChunkReply:
        try:
            chunk: ChunkReply = self._transact(
                PacketType.READ_CHUNK, ChunkRequest(shot.frame_counter, index).pack(), ChunkReply
            )
        except errors.BoardError as exc:
            if exc.code != ErrorCode.NO_SUCH_FRAME:
                raise
            raise self._explain_missing(shot, exc) from exc
        if chunk.frame_counter != shot.frame_counter or chunk.chunk_index != index:
            raise errors.ProtocolError(
                f"{self.url}: asked for chunk {index} of frame {shot.frame_counter}, got chunk "
                f"{chunk.chunk_index} of frame {chunk.frame_counter}"
            )
        return chunk

    def _frame_stream(self, plan: list[int], integration_us: float | None) -> Iterator[Frame]:
        if integration_us is not None:
            self._run(lambda: self._apply_integration(integration_us))
        queue: deque[int] = deque(plan)
        inflight: deque[_Shot] = deque()
        lost: _BoardReset | _FrameGone | None = None
        losses = 0
        delivered_before = self._n["frames"]
        while queue or inflight:
            try:
                if lost is not None:
                    self._recover(lost)
                    lost = None
                if not inflight:
                    inflight.append(self._shoot(queue[0]))
                    queue.popleft()
                head = inflight[0]
                self._wait_complete(head)
                if queue and len(inflight) == 1:
                    inflight.append(self._shoot(queue[0]))
                    queue.popleft()
                frame = self._read_frame(head)
            except (errors.BoardError, errors.IncompatibleFirmware, errors.ImplausibleReply):
                raise
            except (errors.TransportError, errors.ProtocolError) as exc:
                index = inflight[0].index if inflight else queue[0]
                raise errors.FrameLostError(
                    f"{self.url}: the frame at frequency index {index} was lost after "
                    f"{self._n['frames'] - delivered_before} of {len(plan)} frames: {exc}"
                ) from exc
            except (_BoardReset, _FrameGone) as exc:
                losses += 1
                index = inflight[0].index if inflight else queue[0]
                if losses > self._retries:
                    raise errors.FrameLostError(
                        f"{self.url}: the frame at frequency index {index} was lost "
                        f"{losses} times ({exc}); giving up"
                    ) from None
                self._n["retriggers"] += len(inflight)
                queue.extendleft(shot.index for shot in reversed(inflight))
                inflight.clear()
                lost = exc
                continue
            inflight.popleft()
            losses = 0
            self._n["frames"] += 1
            yield frame


def _check_number(name: str, value: Any, lo: float, hi: float, *, low_open: bool = False) -> None:
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = (lo < value if low_open else lo <= value) and value <= hi
    if not ok:
        bracket = "(" if low_open else "["
        raise errors.SettingError(f"{name} must be a number in {bracket}{lo:g}, {hi:g}], got {value!r}")


def _check_uint(name: str, value: Any, hi: int) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not 0 <= value <= hi:
        raise errors.SettingError(f"{name} must be an integer in 0..{hi}, got {value!r}")


def _first_problem(exc: ValidationError) -> str:
    """``field: what is wrong (got value)`` for the first error of a validation."""
    err = exc.errors()[0]
    field = ".".join(str(p) for p in err.get("loc", ())) or "(reply)"
    msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
    return f"{field}: {msg} (got {printable(repr(err.get('input')))})"
