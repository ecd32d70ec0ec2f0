"""The emulated FPGA board: a byte-level state machine speaking the wire protocol.

:class:`Board` is a byte pipe with no threads and no I/O: the host's bytes go in
through :meth:`Board.write`, complete requests are executed at once and their
replies queued, and :meth:`Board.read` hands the queued bytes out.  Every emulator
server (pty, TCP, pyusb backend, in-process) only pumps bytes between its link and a
board (or a :class:`~mpitof.emulator.faults.FaultyLink` in front of one).

It keeps the register map, programs its PLL model (:mod:`.pll`), times exposures on
an injectable clock (:mod:`.clock`), renders frames with a sensor model, keeps the
last completed frames for readout and retransmission, and answers every request as
``docs/protocol.md`` specifies.
"""

from __future__ import annotations

import math
import threading
import zlib
from collections import Counter, OrderedDict
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from mpitof import constants
from mpitof.emulator.clock import Clock, SimulatedClock
from mpitof.emulator.pll import PllSetting, best_setting
from mpitof.errors import SettingError
from mpitof.protocol import (
    MAX_STATUS_WAIT_US,
    PROTOCOL_MINOR_VERSION,
    PROTOCOL_VERSION,
    REQUEST_PAYLOADS,
    STATE_CHANGING_REQUESTS,
    WRITABLE_REGISTERS,
    BoardFlag,
    BoardState,
    ChunkReply,
    ChunkRequest,
    Control,
    DamagedPacket,
    Decoder,
    ErrorCode,
    ErrorReply,
    FrameHeader,
    FrameRequest,
    IdentifyReply,
    Packet,
    PacketType,
    Register,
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
    chunk_bounds,
    chunk_count,
    encode_packet,
    reply_type,
)
from mpitof.protocol.messages import SERIAL_NUMBER_BYTES

#: Default firmware version of the emulated board, (major, minor, patch).
FIRMWARE_VERSION = (1, 0, 0)
#: Default PLL and integration-timer reference clock, Hz.
REFERENCE_CLOCK_HZ = 50_000_000
#: Default frame bytes per READ_CHUNK reply: 60 rows of one bucket, 8 chunks a frame.
CHUNK_SIZE_BYTES = 19_200
#: Completed frames the board keeps.
FRAME_BUFFER_DEPTH = 2
#: Temperature above which STATUS sets OVER_TEMPERATURE, milli-degrees C.
OVER_TEMPERATURE_MC = 70_000


class Sensor(Protocol):
    """What the board needs from a sensor model (:class:`~mpitof.emulator.sensor.SensorModel`)."""

    width: int
    height: int

    def render(
        self,
        frequency_hz: float,
        integration_time_us: float,
        *,
        frequency_index: int,
        exposure_number: int = 0,
    ) -> np.ndarray: ...


class _Refusal(Exception):
    """A request the board answers with an ERROR reply."""

    def __init__(self, code: ErrorCode, message: str):
        super().__init__(message)
        self.code = code
        self.message = message


@dataclass
class _Exposure:
    frame_counter: int
    frequency_index: int
    pll: PllSetting
    integration_cycles: int
    start_s: float
    end_s: float
    exposure_number: int


@dataclass
class _StoredFrame:
    """A completed exposure in the frame buffer.

    The sensor renders it on first access (header or chunk read), not when the
    exposure completes: the host triggers the next exposure first and reads this
    one out meanwhile, so the render runs during the next exposure, as the
    readout of a real sensor does, instead of delaying the next trigger.
    """

    exposure: _Exposure
    temperature_mc: int
    header: FrameHeader | None = None
    data: bytes | None = None
    read: bool = False


class Board:
    """The emulated board.

    Parameters
    ----------
    sensor : Sensor
        Renders the frames: any object with ``width``, ``height`` and
        ``render(frequency_hz, integration_time_us, *, frequency_index,
        exposure_number) -> (4, height, width) uint16``.
    clock : SimulatedClock or RealTimeClock, optional
        Times exposures; a new :class:`SimulatedClock` by default.
    seed : int, optional
        Makes the boot identifiers (and so everything the board reports) reproducible.
    serial_number : str, optional
        ASCII, at most 16 characters.  Emulator serial numbers start with ``EMU``.
    firmware_version : tuple of int, optional
        (major, minor, patch), each 0..255.
    reference_clock_hz : int, optional
        PLL and integration-timer reference, Hz.
    chunk_size_bytes : int, optional
        Frame bytes per READ_CHUNK reply, even, 1024..61428.
    frame_buffer_depth : int, optional
        Completed frames kept, 1..16.
    emulator : bool, optional
        Set the EMULATOR flag in IDENTIFY (True; only a hardware-in-the-loop stand-in
        would clear it).

    Notes
    -----
    The board starts no threads.  Every public method holds one lock, so a server
    thread and a test thread may share a board.

    Raises
    ------
    SettingError
        If a parameter is outside its range.
    """

    def __init__(
        self,
        sensor: Sensor,
        *,
        clock: Clock | None = None,
        seed: int = 0,
        serial_number: str = "EMU-00000001",
        firmware_version: tuple[int, int, int] = FIRMWARE_VERSION,
        reference_clock_hz: int = REFERENCE_CLOCK_HZ,
        chunk_size_bytes: int = CHUNK_SIZE_BYTES,
        frame_buffer_depth: int = FRAME_BUFFER_DEPTH,
        emulator: bool = True,
    ):
        if not (serial_number.isascii() and 1 <= len(serial_number) <= SERIAL_NUMBER_BYTES):
            raise SettingError(
                f"serial number {serial_number!r} must be 1..{SERIAL_NUMBER_BYTES} ASCII characters"
            )
        if len(firmware_version) != 3 or not all(0 <= v <= 255 for v in firmware_version):
            raise SettingError(f"firmware version {firmware_version} must be 3 numbers in 0..255")
        if not 5_000_000 <= reference_clock_hz <= 1_000_000_000:
            raise SettingError(f"reference clock {reference_clock_hz} Hz outside 5 MHz..1 GHz")
        if not (1024 <= chunk_size_bytes <= ChunkReply.MAX_DATA_BYTES and chunk_size_bytes % 2 == 0):
            raise SettingError(
                f"chunk size {chunk_size_bytes} must be even and in 1024..{ChunkReply.MAX_DATA_BYTES}"
            )
        if not 1 <= frame_buffer_depth <= 16:
            raise SettingError(f"frame buffer depth {frame_buffer_depth} outside 1..16")
        if not (isinstance(seed, int) and seed >= 0):
            raise SettingError(f"seed must be an integer >= 0, got {seed!r}")
        # At most the PMD19k-2's size: a sweep file holds no larger frames.
        if not (1 <= sensor.width <= constants.SENSOR_WIDTH and 1 <= sensor.height <= constants.SENSOR_HEIGHT):
            raise SettingError(
                f"sensor size {sensor.width}x{sensor.height} outside 1..{constants.SENSOR_WIDTH}"
                f"x1..{constants.SENSOR_HEIGHT} (the PMD19k-2's)"
            )
        self.sensor = sensor
        self.clock: Clock = clock if clock is not None else SimulatedClock()
        self.seed = seed
        self.serial_number = serial_number
        self.firmware_version = tuple(firmware_version)
        self.reference_clock_hz = int(reference_clock_hz)
        self.chunk_size_bytes = int(chunk_size_bytes)
        self.frame_buffer_depth = int(frame_buffer_depth)
        self.emulator = bool(emulator)
        self.base_frequency_hz = round(constants.BASE_FREQUENCY_HZ)
        self.min_frequency_index = 1
        self.max_frequency_index = constants.MAX_FREQUENCY_INDEX
        self.min_integration_time_us = round(constants.MIN_INTEGRATION_TIME_US)
        self.max_integration_time_us = round(constants.MAX_INTEGRATION_TIME_US)
        self.default_integration_cycles = self._cycles_for_ns(
            round(constants.DEFAULT_INTEGRATION_TIME_US * 1000)
        )
        #: Counts of what the board did: requests by type name, errors by code
        #: name, ``cache_hits``, ``frames_rendered``, ``resets``.
        self.counters: Counter[str] = Counter()
        self.boot_count = 0
        #: Exposures started since the board was built, across resets.
        self.exposures_started = 0
        self._lock = threading.RLock()
        self._out = bytearray()
        self._power_on(keep_output=False)

    # -- byte pipe -----------------------------------------------------------------

    def write(self, data: bytes | bytearray | memoryview) -> None:
        """Take bytes from the host; execute every complete request, queue its reply."""
        with self._lock:
            for item in self._decoder.feed(data):
                self._answer_pending_status()
                if isinstance(item, DamagedPacket):
                    self._refuse(item.header.seq, item.header.type, _Refusal(
                        ErrorCode.BAD_CRC, "packet CRC-32 check failed"))
                    continue
                self._handle(item)
                if self._reset_requested:
                    self._power_on(keep_output=True)

    def read(self, max_bytes: int) -> bytes:
        """Return up to ``max_bytes`` queued reply bytes, possibly ``b""``.

        A STATUS request waiting for an exposure is answered here once the exposure
        completes or its wait runs out; with a simulated clock, the clock jumps
        there as soon as nothing else is queued.
        """
        with self._lock:
            self._service()
            if not self._out and self._pending_status is not None:
                due = self._pending_status_due()
                if self.clock.simulated:
                    self.clock.advance_to(due)
                if self.clock.now() >= due:
                    self._service()
                    self._answer_pending_status()
            if max_bytes <= 0 or not self._out:
                return b""
            chunk = bytes(self._out[:max_bytes])
            del self._out[:max_bytes]
            return chunk

    def reset(self) -> None:
        """Power-cycle: registers to defaults, frame buffer and queued replies cleared,
        a new boot identifier."""
        with self._lock:
            self._power_on(keep_output=False)

    # -- introspection (tests, fault injection) ------------------------------------

    @property
    def boot_id(self) -> int:
        """Identifier of the current power-on (never 0)."""
        return self._boot_id

    @property
    def last_triggered_frame_counter(self) -> int:
        """Counter of the latest exposure started since power-on, 0 if none."""
        with self._lock:
            return self._next_frame_counter - 1

    @property
    def pending_output(self) -> int:
        """Reply bytes queued and not yet read."""
        with self._lock:
            return len(self._out)

    def uptime_s(self) -> float:
        """Seconds since power-on."""
        return self.clock.now() - self._boot_time_s

    def temperature_mc(self) -> int:
        """Current sensor temperature, milli-degrees Celsius.

        It drifts slowly as the board warms up: ``30 + 6 (1 - exp(-u / 900 s))``
        degrees after ``u`` seconds of uptime, plus a 0.1 degree ripple.
        """
        u = max(0.0, self.uptime_s())
        celsius = 30.0 + 6.0 * (1.0 - math.exp(-u / 900.0)) + 0.1 * math.sin(2 * math.pi * u / 37.0)
        return round(celsius * 1000.0)

    # -- power-on --------------------------------------------------------------------

    def _power_on(self, *, keep_output: bool) -> None:
        if self.boot_count:
            self.counters["resets"] += 1
        self.boot_count += 1
        self._boot_id = zlib.crc32(
            f"{self.serial_number}/{self.seed}/{self.boot_count}".encode("ascii")
        ) or 1
        self._boot_time_s = self.clock.now()
        self._decoder = Decoder()
        if not keep_output:
            self._out.clear()
        self._reset_requested = False
        self._frequency_index = 0
        self._pll: PllSetting | None = None
        self._integration_cycles = self.default_integration_cycles
        self._scratch = 0
        self._flags = StatusFlag.POWER_ON
        self._exposure: _Exposure | None = None
        self._frames: OrderedDict[int, _StoredFrame] = OrderedDict()
        self._next_frame_counter = 1
        self._exposure_numbers: Counter[tuple[int, int]] = Counter()
        self._cache_key: tuple[int, int, bytes] | None = None
        self._cache_reply = b""
        self._pending_status: tuple[int, float] | None = None

    # -- request dispatch --------------------------------------------------------------

    def _handle(self, packet: Packet) -> None:
        ptype = packet.type
        self.counters[_type_name(ptype)] += 1
        if packet.version != PROTOCOL_VERSION:
            self._refuse(packet.seq, ptype, _Refusal(
                ErrorCode.BAD_VERSION,
                f"protocol version {packet.version} not supported; this board speaks {PROTOCOL_VERSION}",
            ))
            return
        handler = self._HANDLERS.get(ptype)
        if handler is None:
            self._refuse(packet.seq, ptype, _Refusal(
                ErrorCode.UNKNOWN_COMMAND, f"packet type 0x{ptype:02X} is not a request"))
            return
        key = (packet.seq, ptype, packet.payload)
        if ptype in STATE_CHANGING_REQUESTS and key == self._cache_key:
            self.counters["cache_hits"] += 1
            self._out += self._cache_reply
            return
        self._service()
        try:
            _check_length(ptype, packet.payload)
            body = handler(self, packet)
            reply = b"" if body is None else encode_packet(reply_type(ptype), packet.seq, body)
        except _Refusal as refusal:
            reply = self._error_packet(packet.seq, ptype, refusal)
        if ptype in STATE_CHANGING_REQUESTS:
            self._cache_key = key
            self._cache_reply = reply
        elif ptype == PacketType.IDENTIFY:
            self._cache_key = None
            self._cache_reply = b""
        if reply:
            self._out += reply

    def _refuse(self, seq: int, request_type: int, refusal: _Refusal) -> None:
        self._out += self._error_packet(seq, request_type, refusal)

    def _error_packet(self, seq: int, request_type: int, refusal: _Refusal) -> bytes:
        self.counters[f"error_{refusal.code.name}"] += 1
        body = ErrorReply(int(refusal.code), request_type & 0xFF, refusal.message).pack()
        return encode_packet(PacketType.ERROR, seq, body)

    # -- handlers: each returns the reply payload or raises _Refusal -------------------

    def _on_identify(self, packet: Packet) -> bytes:
        major, minor, patch = self.firmware_version
        return IdentifyReply(
            protocol_major=PROTOCOL_VERSION,
            protocol_minor=PROTOCOL_MINOR_VERSION,
            flags=int(BoardFlag.EMULATOR) if self.emulator else 0,
            firmware_version=(major << 16) | (minor << 8) | patch,
            serial_number=self.serial_number,
            sensor_width=self.sensor.width,
            sensor_height=self.sensor.height,
            buckets=constants.BUCKETS,
            adc_bits=constants.ADC_BITS,
            min_frequency_index=self.min_frequency_index,
            max_frequency_index=self.max_frequency_index,
            base_frequency_hz=self.base_frequency_hz,
            reference_clock_hz=self.reference_clock_hz,
            min_integration_time_us=self.min_integration_time_us,
            max_integration_time_us=self.max_integration_time_us,
            chunk_size_bytes=self.chunk_size_bytes,
            boot_id=self._boot_id,
            frame_buffer_depth=self.frame_buffer_depth,
        ).pack()

    def _on_read_reg(self, packet: Packet) -> bytes:
        address = RegisterAddress.unpack(packet.payload).address
        return RegisterValue(address, self._register(address)).pack()

    def _on_write_reg(self, packet: Packet) -> bytes:
        request = RegisterValue.unpack(packet.payload)
        address, value = request.address, request.value
        self._register(address)  # BAD_ADDRESS for an unknown one
        if address not in WRITABLE_REGISTERS:
            raise _Refusal(ErrorCode.READ_ONLY, f"register 0x{address:04X} is read-only")
        if address == Register.CONTROL:
            self._write_control(value)
        elif address == Register.FREQUENCY_INDEX:
            self._program_frequency(value)
        elif address == Register.INTEGRATION_CYCLES:
            self._check_idle("write INTEGRATION_CYCLES")
            lo = self._cycles_for_ns(self.min_integration_time_us * 1000)
            hi = self._cycles_for_ns(self.max_integration_time_us * 1000)
            if not lo <= value <= hi:
                raise _Refusal(
                    ErrorCode.OUT_OF_RANGE, f"integration cycles {value} outside {lo}..{hi}"
                )
            self._integration_cycles = value
        else:
            self._scratch = value
        return RegisterValue(address, self._register(address)).pack()

    def _on_set_frequency(self, packet: Packet) -> bytes:
        index = SetFrequencyRequest.unpack(packet.payload).frequency_index
        pll = self._program_frequency(index)
        return SetFrequencyReply(index, pll.m, pll.n, pll.c, pll.frequency_hz, self._boot_id).pack()

    def _on_set_integration(self, packet: Packet) -> bytes:
        ns = SetIntegrationRequest.unpack(packet.payload).integration_time_ns
        self._check_idle("SET_INTEGRATION")
        lo, hi = self.min_integration_time_us * 1000, self.max_integration_time_us * 1000
        if not lo <= ns <= hi:
            raise _Refusal(
                ErrorCode.OUT_OF_RANGE,
                f"integration time {ns} ns outside {lo}..{hi} ns "
                f"({self.min_integration_time_us}..{self.max_integration_time_us} us)",
            )
        self._integration_cycles = self._cycles_for_ns(ns)
        return SetIntegrationReply(
            self._integration_cycles, self._boot_id, self._integration_us(self._integration_cycles)
        ).pack()

    def _on_trigger(self, packet: Packet) -> bytes:
        exposure = self._start_exposure()
        return TriggerReply(
            frame_counter=exposure.frame_counter,
            frequency_index=exposure.frequency_index,
            integration_cycles=exposure.integration_cycles,
            boot_id=self._boot_id,
            start_time_us=self._board_time_us(exposure.start_s),
        ).pack()

    def _on_status(self, packet: Packet) -> bytes | None:
        wait_us = StatusRequest.unpack(packet.payload).wait_us
        if wait_us > MAX_STATUS_WAIT_US:
            raise _Refusal(
                ErrorCode.OUT_OF_RANGE, f"wait {wait_us} us outside 0..{MAX_STATUS_WAIT_US} us"
            )
        if wait_us and self._exposure is not None:
            self._pending_status = (packet.seq, self.clock.now() + wait_us * 1e-6)
            return None  # answered by read() when the exposure completes
        return self._status_reply().pack()

    def _on_read_frame_header(self, packet: Packet) -> bytes:
        counter = FrameRequest.unpack(packet.payload).frame_counter
        return self._stored_frame(counter).header.pack()

    def _on_read_chunk(self, packet: Packet) -> bytes:
        request = ChunkRequest.unpack(packet.payload)
        frame = self._stored_frame(request.frame_counter)
        header = frame.header
        if request.chunk_index >= header.chunk_count:
            raise _Refusal(
                ErrorCode.NO_SUCH_CHUNK,
                f"frame {header.frame_counter} has chunks 0..{header.chunk_count - 1}, "
                f"not {request.chunk_index}",
            )
        start, stop = chunk_bounds(request.chunk_index, header.total_bytes, header.chunk_size_bytes)
        frame.read = True
        with memoryview(frame.data) as view:
            return ChunkReply(header.frame_counter, request.chunk_index, start, view[start:stop]).pack()

    _HANDLERS = {
        PacketType.IDENTIFY: _on_identify,
        PacketType.READ_REG: _on_read_reg,
        PacketType.WRITE_REG: _on_write_reg,
        PacketType.SET_FREQUENCY: _on_set_frequency,
        PacketType.SET_INTEGRATION: _on_set_integration,
        PacketType.TRIGGER: _on_trigger,
        PacketType.STATUS: _on_status,
        PacketType.READ_FRAME_HEADER: _on_read_frame_header,
        PacketType.READ_CHUNK: _on_read_chunk,
    }

    # -- registers ---------------------------------------------------------------------

    def _register(self, address: int) -> int:
        pll = self._pll
        if address == Register.FIRMWARE_VERSION:
            major, minor, patch = self.firmware_version
            return (major << 16) | (minor << 8) | patch
        if address == Register.PROTOCOL_VERSION:
            return (PROTOCOL_VERSION << 8) | PROTOCOL_MINOR_VERSION
        if address == Register.BOARD_FLAGS:
            return int(BoardFlag.EMULATOR) if self.emulator else 0
        if address == Register.BOOT_ID:
            return self._boot_id
        if address == Register.CONTROL:
            return 0
        if address == Register.STATUS:
            status = self._status_reply()
            return status.state | (status.flags << 8)
        if address == Register.LAST_FRAME_COUNTER:
            return self._last_completed()
        if address == Register.TEMPERATURE_MC:
            return self.temperature_mc() & 0xFFFFFFFF
        if address == Register.UPTIME_MS:
            return int(self.uptime_s() * 1000) & 0xFFFFFFFF
        if address == Register.FREQUENCY_INDEX:
            return self._frequency_index
        if address == Register.PLL_M:
            return pll.m if pll else 0
        if address == Register.PLL_N:
            return pll.n if pll else 0
        if address == Register.PLL_C:
            return pll.c if pll else 0
        if address == Register.INTEGRATION_CYCLES:
            return self._integration_cycles
        if address == Register.SCRATCH:
            return self._scratch
        raise _Refusal(ErrorCode.BAD_ADDRESS, f"no register at address 0x{address:04X}")

    def _write_control(self, value: int) -> None:
        known = int(Control.TRIGGER | Control.CLEAR_FLAGS | Control.SOFT_RESET)
        if value & ~known:
            raise _Refusal(
                ErrorCode.OUT_OF_RANGE,
                f"CONTROL bits 0x{value & ~known:08X} undefined (defined: 0x{known:08X})",
            )
        if value & Control.CLEAR_FLAGS:
            self._flags = StatusFlag(0)
        if value & Control.TRIGGER:
            self._start_exposure()
        if value & Control.SOFT_RESET:
            self._reset_requested = True

    # -- actions -----------------------------------------------------------------------

    def _check_idle(self, what: str) -> None:
        if self._exposure is not None:
            raise _Refusal(
                ErrorCode.BUSY,
                f"cannot {what} while frame {self._exposure.frame_counter} is exposing",
            )

    def _program_frequency(self, index: int) -> PllSetting:
        self._check_idle("change the frequency")
        if not self.min_frequency_index <= index <= self.max_frequency_index:
            raise _Refusal(
                ErrorCode.OUT_OF_RANGE,
                f"frequency index {index} outside "
                f"{self.min_frequency_index}..{self.max_frequency_index}",
            )
        pll = best_setting(index * self.base_frequency_hz, self.reference_clock_hz)
        self._frequency_index = index
        self._pll = pll
        return pll

    def _start_exposure(self) -> _Exposure:
        self._check_idle("TRIGGER")
        if self._pll is None:
            raise _Refusal(
                ErrorCode.NOT_CONFIGURED, "no frequency set since power-on; send SET_FREQUENCY first"
            )
        key = (self._frequency_index, self._integration_cycles)
        number = self._exposure_numbers[key]
        self._exposure_numbers[key] = number + 1
        now = self.clock.now()
        exposure = _Exposure(
            frame_counter=self._next_frame_counter,
            frequency_index=self._frequency_index,
            pll=self._pll,
            integration_cycles=self._integration_cycles,
            start_s=now,
            end_s=now + self._integration_cycles / self.reference_clock_hz,
            exposure_number=number,
        )
        self._next_frame_counter += 1
        self.exposures_started += 1
        self._exposure = exposure
        return exposure

    def _service(self) -> None:
        """Complete the running exposure if its time is up."""
        exposure = self._exposure
        if exposure is None or self.clock.now() < exposure.end_s:
            return
        self._exposure = None
        self._frames[exposure.frame_counter] = _StoredFrame(exposure, self.temperature_mc())
        while len(self._frames) > self.frame_buffer_depth:
            _, evicted = self._frames.popitem(last=False)
            if not evicted.read:
                self._flags |= StatusFlag.FRAME_OVERWRITTEN

    def _render(self, stored: _StoredFrame) -> None:
        """Render a stored exposure's frame and header (once)."""
        exposure = stored.exposure
        integration_us = self._integration_us(exposure.integration_cycles)
        buckets = self.sensor.render(
            exposure.pll.frequency_hz,
            integration_us,
            frequency_index=exposure.frequency_index,
            exposure_number=exposure.exposure_number,
        )
        expected = (constants.BUCKETS, self.sensor.height, self.sensor.width)
        if buckets.shape != expected or buckets.dtype != np.uint16:
            raise TypeError(
                f"sensor rendered {buckets.dtype} {buckets.shape}, expected uint16 {expected}"
            )
        data = np.ascontiguousarray(buckets, dtype="<u2").tobytes()
        self.counters["frames_rendered"] += 1
        header = FrameHeader(
            frame_counter=exposure.frame_counter,
            boot_id=self._boot_id,
            frequency_index=exposure.frequency_index,
            chunk_count=chunk_count(len(data), self.chunk_size_bytes),
            chunk_size_bytes=self.chunk_size_bytes,
            total_bytes=len(data),
            frame_crc32=zlib.crc32(data),
            frequency_hz=exposure.pll.frequency_hz,
            integration_cycles=exposure.integration_cycles,
            temperature_mc=stored.temperature_mc,
            timestamp_us=self._board_time_us(exposure.start_s),
            integration_time_us=integration_us,
            width=self.sensor.width,
            height=self.sensor.height,
            buckets=constants.BUCKETS,
            bytes_per_sample=2,
        )
        stored.header, stored.data = header, data

    def _stored_frame(self, counter: int) -> _StoredFrame:
        frame = self._frames.get(counter)
        if frame is None:
            held = ", ".join(str(c) for c in self._frames) or "none"
            exposing = f"; exposing: {self._exposure.frame_counter}" if self._exposure else ""
            raise _Refusal(
                ErrorCode.NO_SUCH_FRAME,
                f"frame {counter} is not in the buffer (frames held: {held}{exposing})",
            )
        if frame.data is None:
            self._render(frame)
        return frame

    # -- status ------------------------------------------------------------------------

    def _last_completed(self) -> int:
        return next(reversed(self._frames)) if self._frames else 0

    def _status_reply(self) -> StatusReply:
        exposure = self._exposure
        now = self.clock.now()
        temperature = self.temperature_mc()
        if temperature > OVER_TEMPERATURE_MC:
            self._flags |= StatusFlag.OVER_TEMPERATURE
        if exposure is not None:
            state = BoardState.EXPOSING
            remaining = max(0, math.ceil((exposure.end_s - now) * 1e6))
        else:
            state = BoardState.READY if self._frames else BoardState.IDLE
            remaining = 0
        return StatusReply(
            state=int(state),
            flags=int(self._flags),
            last_frame_counter=self._last_completed(),
            exposing_frame_counter=exposure.frame_counter if exposure else 0,
            remaining_us=remaining,
            temperature_mc=temperature,
            boot_id=self._boot_id,
            uptime_us=self._board_time_us(now),
        )

    def _pending_status_due(self) -> float:
        assert self._pending_status is not None
        deadline = self._pending_status[1]
        if self._exposure is None:
            return self.clock.now()
        return min(deadline, self._exposure.end_s)

    def _answer_pending_status(self) -> None:
        if self._pending_status is None:
            return
        seq = self._pending_status[0]
        self._pending_status = None
        self._out += encode_packet(PacketType.STATUS_REPLY, seq, self._status_reply().pack())

    # -- units -------------------------------------------------------------------------

    def _cycles_for_ns(self, ns: int) -> int:
        """Reference-clock cycles nearest to ``ns`` nanoseconds (halves round up)."""
        return (ns * self.reference_clock_hz + 500_000_000) // 1_000_000_000

    def _integration_us(self, cycles: int) -> float:
        return cycles * 1e6 / self.reference_clock_hz

    def _board_time_us(self, t: float) -> int:
        return max(0, int(round((t - self._boot_time_s) * 1e6)))

    def __repr__(self) -> str:
        return (
            f"<Board {self.serial_number} boot {self.boot_count} "
            f"sensor {self.sensor.width}x{self.sensor.height} clock {self.clock!r}>"
        )


def _check_length(ptype: int, payload: bytes) -> None:
    layout = REQUEST_PAYLOADS.get(PacketType(ptype))
    size = layout.size() if layout is not None else 0
    if len(payload) != size:
        raise _Refusal(
            ErrorCode.BAD_LENGTH,
            f"{PacketType(ptype).name} payload must be {size} bytes, got {len(payload)}",
        )


def _type_name(ptype: int) -> str:
    try:
        return PacketType(ptype).name
    except ValueError:
        return f"type_0x{ptype:02X}"
