"""The emulated FPGA board: a byte-level state machine speaking the wire protocol.

:class:`Board` is a byte pipe with no threads and no I/O: the host's bytes go in
through :meth:`Board.write`, complete requests are executed at once and their
replies queued, and :meth:`Board.read` hands the queued bytes out.  Every emulator
server (pty, TCP, pyusb backend, in-process) only pumps bytes between its link and a
board (or a :class:`~mpitof.emulator.faults.FaultyLink` in front of one).

The board is the packet side: it decodes requests, checks their length and
version, answers a retransmitted state-changing request from its reply cache, holds
a STATUS request that waits for an exposure, and turns every refusal into an ERROR
reply, as ``docs/protocol.md`` specifies.  What a request acts on (registers, PLL,
integration timer, status flags, frame buffer) is :class:`~mpitof.emulator.core.BoardCore`,
which knows no bytes; the frame buffer is :mod:`.frames`.
"""

from __future__ import annotations

import threading
import zlib
from collections import Counter
from collections.abc import Callable
from typing import Any

from mpitof.emulator.clock import Clock, SimulatedClock
from mpitof.emulator.core import WARMUP_TIME_CONSTANT_S, BoardCore, Refusal
from mpitof.emulator.frames import Sensor
from mpitof.errors import SettingError
from mpitof.protocol import (
    MAX_STATUS_WAIT_US,
    PROTOCOL_VERSION,
    REQUEST_PAYLOADS,
    STATE_CHANGING_REQUESTS,
    ChunkReply,
    ChunkRequest,
    DamagedPacket,
    Decoder,
    ErrorCode,
    ErrorReply,
    FrameRequest,
    Packet,
    PacketType,
    RegisterAddress,
    RegisterValue,
    SetFrequencyReply,
    SetFrequencyRequest,
    SetIntegrationReply,
    SetIntegrationRequest,
    StatusRequest,
    TriggerReply,
    chunk_bounds,
    encode_packet,
    reply_type,
)
from mpitof.protocol.messages import SERIAL_NUMBER_BYTES

#: Default firmware version of the emulated board, (major, minor, patch): it speaks
#: protocol 1.3 (firmware 1.2.x speaks 1.2, 1.1.x speaks 1.1, 1.0.x speaks 1.0, :mod:`mpitof.emulator.core`).
FIRMWARE_VERSION = (1, 3, 0)
#: Default PLL and integration-timer reference clock, Hz.
REFERENCE_CLOCK_HZ = 50_000_000
#: Default frame bytes per READ_CHUNK reply: 60 rows of one bucket, 8 chunks a frame.
CHUNK_SIZE_BYTES = 19_200
#: Completed frames the board keeps.
FRAME_BUFFER_DEPTH = 2


def _setting(name: str, doc: str, *, settable: bool = False) -> property:
    """A read-through property of the board for a setting held by its core."""

    def get(board: Board) -> Any:
        return getattr(board._core, name)

    def put(board: Board, value: Any) -> None:
        setattr(board._core, name, value)

    return property(get, put if settable else None, doc=doc)


class Board:
    """The emulated board.

    Parameters
    ----------
    sensor : Sensor
        Renders the frames: any object with ``width``, ``height`` and
        ``render(frequency_hz, integration_time_us, *, frequency_index,
        exposure_number, time_s, temperature_c) -> (4, height, width) uint16``
        (``time_s``: the board time of the exposure's middle, for scenes that
        move; ``temperature_c``: the temperature its frame header reports), and,
        for a shifted or 8-bucket exposure, ``phase_shift_rad`` and ``n_buckets``.
    clock : SimulatedClock or RealTimeClock, optional
        Times exposures; a new :class:`SimulatedClock` by default.
    seed : int, optional
        Makes the boot identifiers (and so everything the board reports) reproducible.
    serial_number : str, optional
        ASCII, at most 16 characters.  Emulator serial numbers start with ``EMU``.
    firmware_version : tuple of int, optional
        (major, minor, patch), each 0..255; 1.0.x makes a protocol 1.0 board.
    reference_clock_hz : int, optional
        PLL and integration-timer reference, Hz.
    chunk_size_bytes : int, optional
        Frame bytes per READ_CHUNK reply, even, 1024..61428.
    frame_buffer_depth : int, optional
        Completed frames kept, 1..16.
    emulator : bool, optional
        Set the EMULATOR flag in IDENTIFY (True; only a hardware-in-the-loop stand-in
        would clear it).
    warmup_time_constant_s : float, optional
        Time constant of the sensor's warm-up from 30 to 36 C, seconds (900).
    core : callable, optional
        Builds the device state behind the packets, with
        :class:`~mpitof.emulator.core.BoardCore`'s arguments (the default: that
        class).  A subclass changes what the board accepts, as the replay board of
        :mod:`mpitof.emulator.replay` does.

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
        warmup_time_constant_s: float = WARMUP_TIME_CONSTANT_S,
        core: Callable[..., BoardCore] = BoardCore,
    ):
        if not (serial_number.isascii() and 1 <= len(serial_number) <= SERIAL_NUMBER_BYTES):
            raise SettingError(
                f"serial number {serial_number!r} must be 1..{SERIAL_NUMBER_BYTES} ASCII characters"
            )
        if not (isinstance(seed, int) and seed >= 0):
            raise SettingError(f"seed must be an integer >= 0, got {seed!r}")
        self.clock: Clock = clock if clock is not None else SimulatedClock()
        #: Counts of what the board did: requests by type name, errors by code
        #: name, ``cache_hits``, ``frames_rendered``, ``resets``.
        self.counters: Counter[str] = Counter()
        self._core = core(  # checks the other settings
            sensor,
            self.clock,
            firmware_version=firmware_version,
            emulator=emulator,
            reference_clock_hz=reference_clock_hz,
            chunk_size_bytes=chunk_size_bytes,
            frame_buffer_depth=frame_buffer_depth,
            counters=self.counters,
            warmup_time_constant_s=warmup_time_constant_s,
        )
        self.sensor = sensor
        self.seed = seed
        self.serial_number = serial_number
        self.boot_count = 0
        self._lock = threading.RLock()
        self._out = bytearray()
        self._power_on(keep_output=False)

    # The settings the core checked and holds (one copy of each).
    firmware_version = _setting("firmware_version", "(major, minor, patch) of the firmware.")
    reference_clock_hz = _setting("reference_clock_hz", "PLL and integration-timer reference, Hz.")
    chunk_size_bytes = _setting("chunk_size_bytes", "Frame bytes per READ_CHUNK reply.")
    frame_buffer_depth = _setting("frame_buffer_depth", "Completed frames kept.")
    emulator = _setting("emulator", "Whether IDENTIFY sets the EMULATOR flag (settable).", settable=True)

    # -- byte pipe -----------------------------------------------------------------

    def write(self, data: bytes | bytearray | memoryview) -> None:
        """Take bytes from the host; execute every complete request, queue its reply."""
        with self._lock:
            for item in self._decoder.feed(data):
                self._answer_pending_status()
                if isinstance(item, DamagedPacket):
                    self._refuse(item.header.seq, item.header.type, Refusal(
                        ErrorCode.BAD_CRC, "packet CRC-32 check failed"))
                    continue
                self._handle(item)
                if self._core.reset_requested:
                    self._power_on(keep_output=True)

    def read(self, max_bytes: int) -> bytes:
        """Return up to ``max_bytes`` queued reply bytes, possibly ``b""``.

        A STATUS request waiting for an exposure is answered here once the exposure
        completes or its wait runs out; with a simulated clock, the clock jumps
        there as soon as nothing else is queued.
        """
        with self._lock:
            self._core.service()
            if not self._out and self._pending_status is not None:
                due = self._pending_status_due()
                if self.clock.simulated:
                    self.clock.advance_to(due)
                if self.clock.now() >= due:
                    self._core.service()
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
        return self._core.boot_id

    @property
    def exposures_started(self) -> int:
        """Exposures started since the board was built, across resets."""
        return self._core.exposures_started

    @property
    def last_triggered_frame_counter(self) -> int:
        """Counter of the latest exposure started since power-on, 0 if none."""
        with self._lock:
            return self._core.frames.next_frame_counter - 1

    @property
    def pending_output(self) -> int:
        """Reply bytes queued and not yet read."""
        with self._lock:
            return len(self._out)

    def uptime_s(self) -> float:
        """Seconds since power-on."""
        return self._core.uptime_s()

    def temperature_mc(self) -> int:
        """Current sensor temperature, milli-degrees Celsius (see
        :meth:`~mpitof.emulator.core.BoardCore.temperature_mc`)."""
        return self._core.temperature_mc()

    # -- the scene (the emulator's stand-in for moving things in front of the camera) ---

    def scene_parameter(self, name: str) -> Any:
        """The current value of a scene parameter: a name from the scene's
        ``[parameters]`` table (``sheet_distance_m``) or a dotted path
        (``layers.0.depth_m``, ``ambient``).

        Raises
        ------
        ConfigError
            If the sensor has no scene, or the scene has no such parameter.
        """
        from mpitof.errors import ConfigError

        scene = self._scene()
        value: Any = scene
        for part in scene.parameters.get(name, name).split("."):
            try:
                value = value[int(part)] if part.isdigit() else getattr(value, part)
            except (AttributeError, IndexError, TypeError):
                parameters = ", ".join(sorted(scene.parameters)) or "(none)"
                raise ConfigError(
                    f"scene {scene.name!r} has no parameter {name!r}; its parameters: {parameters}, "
                    "or a dotted path such as layers.0.depth_m"
                ) from None
        return value

    def set_scene_parameter(self, name: str, value: float | int | str) -> Any:
        """Change one scene parameter on the running board, as a URL override would
        at start-up: the next exposure sees the new value.

        Parameters
        ----------
        name : str
            A scene parameter or dotted path (as :meth:`scene_parameter` takes).
        value : float, int or str
            The new value; converted and range-checked like the scene file's own.

        Returns
        -------
        The value now in the scene (as :meth:`scene_parameter` reads it).

        Raises
        ------
        ConfigError
            If the name is unknown or the value is out of range (one line each).
        """
        from mpitof.emulator.scene import Scene

        text = repr(float(value)) if isinstance(value, (int, float)) and not isinstance(value, bool) else str(value)
        with self._lock:
            scene = self._scene()
            self.scene_parameter(name)  # names an existing parameter
            changed = Scene.from_dict(
                scene.model_dump(mode="json"), source="live scene", overrides={name: text}
            )
            self.sensor.set_scene(changed)  # type: ignore[attr-defined]
        return self.scene_parameter(name)

    def _scene(self) -> Any:
        from mpitof.errors import ConfigError

        scene = getattr(self.sensor, "scene", None)
        if scene is None or not hasattr(self.sensor, "set_scene"):
            raise ConfigError("this emulated board's sensor has no scene to change")
        return scene

    # -- power-on --------------------------------------------------------------------

    def _power_on(self, *, keep_output: bool) -> None:
        if self.boot_count:
            self.counters["resets"] += 1
        self.boot_count += 1
        self._core.power_on(
            zlib.crc32(f"{self.serial_number}/{self.seed}/{self.boot_count}".encode("ascii")) or 1
        )
        self._decoder = Decoder()
        if not keep_output:
            self._out.clear()
        self._cache_key: tuple[int, int, bytes] | None = None
        self._cache_reply = b""
        self._pending_status: tuple[int, float] | None = None

    # -- request dispatch --------------------------------------------------------------

    def _handle(self, packet: Packet) -> None:
        ptype = packet.type
        self.counters[_type_name(ptype)] += 1
        if packet.version != PROTOCOL_VERSION:
            self._refuse(packet.seq, ptype, Refusal(
                ErrorCode.BAD_VERSION,
                f"protocol version {packet.version} not supported; this board speaks {PROTOCOL_VERSION}",
            ))
            return
        handler = self._HANDLERS.get(ptype)
        if handler is None:
            self._refuse(packet.seq, ptype, Refusal(
                ErrorCode.UNKNOWN_COMMAND, f"packet type 0x{ptype:02X} is not a request"))
            return
        key = (packet.seq, ptype, packet.payload)
        if ptype in STATE_CHANGING_REQUESTS and key == self._cache_key:
            self.counters["cache_hits"] += 1
            self._out += self._cache_reply
            return
        self._core.service()
        try:
            _check_length(ptype, packet.payload)
            body = handler(self, packet)
            reply = b"" if body is None else encode_packet(reply_type(ptype), packet.seq, body)
        except Refusal as refusal:
            reply = self._error_packet(packet.seq, ptype, refusal)
        if ptype in STATE_CHANGING_REQUESTS:
            self._cache_key = key
            self._cache_reply = reply
        elif ptype == PacketType.IDENTIFY:
            self._cache_key = None
            self._cache_reply = b""
        if reply:
            self._out += reply

    def _refuse(self, seq: int, request_type: int, refusal: Refusal) -> None:
        self._out += self._error_packet(seq, request_type, refusal)

    def _error_packet(self, seq: int, request_type: int, refusal: Refusal) -> bytes:
        self.counters[f"error_{refusal.code.name}"] += 1
        body = ErrorReply(int(refusal.code), request_type & 0xFF, refusal.message).pack()
        return encode_packet(PacketType.ERROR, seq, body)

    # -- handlers: each returns the reply payload or raises Refusal --------------------

    def _on_identify(self, packet: Packet) -> bytes:
        return self._core.identify(self.serial_number).pack()

    def _on_read_reg(self, packet: Packet) -> bytes:
        address = RegisterAddress.unpack(packet.payload).address
        return RegisterValue(address, self._core.register(address)).pack()

    def _on_write_reg(self, packet: Packet) -> bytes:
        request = RegisterValue.unpack(packet.payload)
        self._core.write_register(request.address, request.value)
        return RegisterValue(request.address, self._core.register(request.address)).pack()

    def _on_set_frequency(self, packet: Packet) -> bytes:
        index = SetFrequencyRequest.unpack(packet.payload).frequency_index
        pll = self._core.program_frequency(index)
        return SetFrequencyReply(index, pll.m, pll.n, pll.c, pll.frequency_hz, self._core.boot_id).pack()

    def _on_set_integration(self, packet: Packet) -> bytes:
        ns = SetIntegrationRequest.unpack(packet.payload).integration_time_ns
        cycles = self._core.set_integration_ns(ns)
        return SetIntegrationReply(cycles, self._core.boot_id, self._core.frames.integration_us(cycles)).pack()

    def _on_trigger(self, packet: Packet) -> bytes:
        exposure = self._core.start_exposure()
        return TriggerReply(
            frame_counter=exposure.frame_counter,
            frequency_index=exposure.frequency_index,
            integration_cycles=exposure.integration_cycles,
            boot_id=self._core.boot_id,
            start_time_us=self._core.frames.board_time_us(exposure.start_s),
        ).pack()

    def _on_status(self, packet: Packet) -> bytes | None:
        wait_us = StatusRequest.unpack(packet.payload).wait_us
        if wait_us > MAX_STATUS_WAIT_US:
            raise Refusal(ErrorCode.OUT_OF_RANGE, f"wait {wait_us} us outside 0..{MAX_STATUS_WAIT_US} us")
        if wait_us and self._core.exposing is not None:
            self._pending_status = (packet.seq, self.clock.now() + wait_us * 1e-6)
            return None  # answered by read() when the exposure completes
        return self._core.status_reply().pack()

    def _on_read_frame_header(self, packet: Packet) -> bytes:
        counter = FrameRequest.unpack(packet.payload).frame_counter
        return self._core.stored_frame(counter).header.pack()

    def _on_read_chunk(self, packet: Packet) -> bytes:
        request = ChunkRequest.unpack(packet.payload)
        frame = self._core.stored_frame(request.frame_counter)
        header = frame.header
        if request.chunk_index >= header.chunk_count:
            raise Refusal(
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

    # -- a STATUS request that waits for an exposure ---------------------------------

    def _pending_status_due(self) -> float:
        assert self._pending_status is not None
        deadline = self._pending_status[1]
        exposure = self._core.exposing
        if exposure is None:
            return self.clock.now()
        return min(deadline, exposure.end_s)

    def _answer_pending_status(self) -> None:
        if self._pending_status is None:
            return
        seq = self._pending_status[0]
        self._pending_status = None
        self._out += encode_packet(PacketType.STATUS_REPLY, seq, self._core.status_reply().pack())

    def __repr__(self) -> str:
        return (
            f"<Board {self.serial_number} boot {self.boot_count} "
            f"sensor {self.sensor.width}x{self.sensor.height} clock {self.clock!r}>"
        )


def _check_length(ptype: int, payload: bytes) -> None:
    layout = REQUEST_PAYLOADS.get(PacketType(ptype))
    size = layout.size() if layout is not None else 0
    if len(payload) != size:
        raise Refusal(
            ErrorCode.BAD_LENGTH,
            f"{PacketType(ptype).name} payload must be {size} bytes, got {len(payload)}",
        )


def _type_name(ptype: int) -> str:
    try:
        return PacketType(ptype).name
    except ValueError:
        return f"type_0x{ptype:02X}"
