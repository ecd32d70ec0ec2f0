"""Fixed-size payload layouts of the requests and replies, and the payload class of
each packet type (little-endian, no padding between fields).

Each class is one payload: :meth:`pack` gives its bytes, :meth:`unpack` parses them
and raises :class:`~mpitof.errors.ProtocolError` on a wrong length or a field that
cannot be read.  Requests with an empty payload (IDENTIFY, TRIGGER) have no class.
The two variable-length payloads (READ_CHUNK and ERROR replies) are in
:mod:`mpitof.protocol.variable`.  ``docs/protocol.md`` has the byte tables.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, fields
from typing import ClassVar, Self

from mpitof.errors import ProtocolError
from mpitof.protocol.codes import PacketType
from mpitof.protocol.variable import MAX_ERROR_MESSAGE_BYTES, ChunkReply, ErrorReply

# The variable-length payloads live in mpitof.protocol.variable; re-exported here.
__all__ = [
    "MAX_ERROR_MESSAGE_BYTES",
    "MAX_STATUS_WAIT_US",
    "REPLY_PAYLOADS",
    "REQUEST_PAYLOADS",
    "SERIAL_NUMBER_BYTES",
    "ChunkReply",
    "ChunkRequest",
    "ErrorReply",
    "FrameHeader",
    "FrameRequest",
    "IdentifyReply",
    "RegisterAddress",
    "RegisterValue",
    "SetFrequencyReply",
    "SetFrequencyRequest",
    "SetIntegrationReply",
    "SetIntegrationRequest",
    "StatusReply",
    "StatusRequest",
    "TriggerReply",
]

#: Bytes of the serial-number field of IDENTIFY (ASCII, NUL-padded).
SERIAL_NUMBER_BYTES = 16
#: Longest wait a STATUS request may ask for, microseconds.
MAX_STATUS_WAIT_US = 2_000_000


class _Fixed:
    """A payload of fixed size: the dataclass fields in ``_STRUCT`` order."""

    _STRUCT: ClassVar[struct.Struct]

    def pack(self) -> bytes:
        """The payload bytes.

        Raises
        ------
        ProtocolError
            If a field does not fit its wire type.
        """
        # Every subclass is a dataclass; this mixin itself is not, hence the ignore.
        values = [getattr(self, f.name) for f in fields(self)]  # type: ignore[arg-type]
        try:
            return self._STRUCT.pack(*values)
        except struct.error as exc:
            raise ProtocolError(f"cannot encode {type(self).__name__}{tuple(values)}: {exc}") from exc

    @classmethod
    def unpack(cls, payload: bytes | bytearray | memoryview) -> Self:
        """Parse a payload.

        Raises
        ------
        ProtocolError
            If the payload does not have the layout's exact size.
        """
        size = cls._STRUCT.size
        if len(payload) != size:
            raise ProtocolError(
                f"{cls.__name__} payload must be {size} bytes, got {len(payload)}"
            )
        return cls(*cls._STRUCT.unpack(payload))

    @classmethod
    def size(cls) -> int:
        """The payload size, bytes."""
        return cls._STRUCT.size


@dataclass(frozen=True, slots=True)
class IdentifyReply(_Fixed):
    """Reply to IDENTIFY: who the board is and what it allows (64 bytes)."""

    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<BBHI16sHHBBHHHIIIIIII")

    protocol_major: int
    """Protocol major version (also in every header)."""
    protocol_minor: int
    """Protocol minor version."""
    flags: int
    """:class:`~mpitof.protocol.codes.BoardFlag` bits."""
    firmware_version: int
    """Firmware version ``major << 16 | minor << 8 | patch``."""
    serial_number: str
    """Serial number, ASCII, at most 16 characters."""
    sensor_width: int
    """Sensor width, pixels."""
    sensor_height: int
    """Sensor height, pixels."""
    buckets: int
    """Correlation buckets per frame."""
    adc_bits: int
    """ADC resolution, bits."""
    min_frequency_index: int
    """Lowest frequency index n."""
    max_frequency_index: int
    """Highest frequency index n."""
    bucket_counts: int
    """Bit ``N - 1`` set for each bucket count N the BUCKETS register takes; 0 from a
    1.0 board (it samples ``buckets`` only).  Bytes 34-35, reserved in 1.0."""
    base_frequency_hz: int
    """Base modulation frequency f0, Hz (f_n = n * f0)."""
    reference_clock_hz: int
    """Reference clock of the PLL and of the integration timer, Hz."""
    min_integration_time_us: int
    """Shortest integration time, microseconds."""
    max_integration_time_us: int
    """Longest integration time, microseconds."""
    chunk_size_bytes: int
    """Frame bytes per READ_CHUNK reply (the last chunk may be shorter)."""
    boot_id: int
    """Identifier of this power-on; changes at every reset."""
    frame_buffer_depth: int
    """How many completed frames the board keeps."""

    def pack(self) -> bytes:
        serial = self.serial_number.encode("ascii", errors="replace")
        if not self.serial_number.isascii() or len(serial) > SERIAL_NUMBER_BYTES:
            raise ProtocolError(
                f"serial number {self.serial_number!r} must be ASCII of at most "
                f"{SERIAL_NUMBER_BYTES} characters"
            )
        values = [getattr(self, f.name) for f in fields(self)]
        values[4] = serial
        try:
            return self._STRUCT.pack(*values)
        except struct.error as exc:
            raise ProtocolError(f"cannot encode IdentifyReply: {exc}") from exc

    @classmethod
    def unpack(cls, payload: bytes | bytearray | memoryview) -> Self:
        if len(payload) != cls._STRUCT.size:
            raise ProtocolError(
                f"IdentifyReply payload must be {cls._STRUCT.size} bytes, got {len(payload)}"
            )
        values = list(cls._STRUCT.unpack(payload))
        values[4] = values[4].rstrip(b"\0").decode("ascii", errors="replace")
        return cls(*values)


@dataclass(frozen=True, slots=True)
class RegisterAddress(_Fixed):
    """READ_REG request: a register address (4 bytes)."""

    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<H2x")

    address: int
    """Register address, 0..65535."""


@dataclass(frozen=True, slots=True)
class RegisterValue(_Fixed):
    """WRITE_REG request, and the READ_REG and WRITE_REG replies (8 bytes)."""

    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<H2xI")

    address: int
    """Register address, 0..65535."""
    value: int
    """Register value, 0..2**32-1 (in a reply: the value read back)."""


@dataclass(frozen=True, slots=True)
class SetFrequencyRequest(_Fixed):
    """SET_FREQUENCY request (4 bytes)."""

    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<H2x")

    frequency_index: int
    """Frequency index n, ``min_frequency_index..max_frequency_index``."""


@dataclass(frozen=True, slots=True)
class SetFrequencyReply(_Fixed):
    """SET_FREQUENCY reply: the PLL setting applied (20 bytes).

    ``frequency_hz`` is ``reference_clock_hz * pll_m / (pll_n * pll_c)``, the exact
    quotient rounded once to float64.
    """

    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<HHHHdI")

    frequency_index: int
    """Frequency index n now programmed."""
    pll_m: int
    """PLL feedback multiplier M."""
    pll_n: int
    """PLL pre-divider N."""
    pll_c: int
    """Output divider C."""
    frequency_hz: float
    """The modulation frequency actually synthesized, Hz."""
    boot_id: int
    """The board's boot identifier (a host notices a reset before it triggers)."""


@dataclass(frozen=True, slots=True)
class SetIntegrationRequest(_Fixed):
    """SET_INTEGRATION request (4 bytes)."""

    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<I")

    integration_time_ns: int
    """Requested integration time, nanoseconds."""


@dataclass(frozen=True, slots=True)
class SetIntegrationReply(_Fixed):
    """SET_INTEGRATION reply: the integration time applied (16 bytes)."""

    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<IId")

    integration_cycles: int
    """Reference-clock cycles of the integration timer."""
    boot_id: int
    """The board's boot identifier."""
    integration_time_us: float
    """``integration_cycles * 1e6 / reference_clock_hz``, microseconds."""


@dataclass(frozen=True, slots=True)
class TriggerReply(_Fixed):
    """TRIGGER reply: the exposure just started (24 bytes)."""

    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<IH2xIIQ")

    frame_counter: int
    """Counter the frame of this exposure will carry (1 for the first after power-on)."""
    frequency_index: int
    """Frequency index of the exposure."""
    integration_cycles: int
    """Integration time of the exposure, reference-clock cycles."""
    boot_id: int
    """The board's boot identifier."""
    start_time_us: int
    """Board time at the start of the exposure, microseconds since power-on."""


@dataclass(frozen=True, slots=True)
class StatusRequest(_Fixed):
    """STATUS request (4 bytes)."""

    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<I")

    wait_us: int
    """0: answer at once.  Otherwise, while an exposure runs, answer when it completes
    or after ``wait_us`` microseconds, whichever comes first (at most 2,000,000)."""


@dataclass(frozen=True, slots=True)
class StatusReply(_Fixed):
    """STATUS reply (32 bytes)."""

    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<BB2xIIIiIQ")

    state: int
    """:class:`~mpitof.protocol.codes.BoardState`."""
    flags: int
    """:class:`~mpitof.protocol.codes.StatusFlag` bits."""
    last_frame_counter: int
    """Counter of the last completed frame, 0 if none since power-on."""
    exposing_frame_counter: int
    """Counter of the exposure running, 0 if none."""
    remaining_us: int
    """Microseconds until the running exposure completes, 0 if none."""
    temperature_mc: int
    """Sensor temperature, milli-degrees Celsius."""
    boot_id: int
    """The board's boot identifier."""
    uptime_us: int
    """Microseconds since power-on."""


@dataclass(frozen=True, slots=True)
class FrameRequest(_Fixed):
    """READ_FRAME_HEADER request (4 bytes)."""

    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<I")

    frame_counter: int
    """Counter of the frame."""


@dataclass(frozen=True, slots=True)
class FrameHeader(_Fixed):
    """READ_FRAME_HEADER reply: everything about one completed frame (64 bytes).

    The frame's data is ``buckets * height * width`` samples of ``bytes_per_sample``
    bytes, little-endian unsigned, bucket-major then row-major: sample ``(q, y, x)``
    starts at byte ``bytes_per_sample * ((q * height + y) * width + x)``, ``(y, x)``
    counted from the window's corner.  The last fields have defaults (no shift, the
    whole sensor), so that 1.0 code building headers still works.
    """

    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<IIHHIIIdIiQdHHBBH")

    frame_counter: int
    """Counter of the frame."""
    boot_id: int
    """Boot identifier of the board when it took the frame."""
    frequency_index: int
    """Frequency index n of the exposure."""
    chunk_count: int
    """Number of chunks, ``ceil(total_bytes / chunk_size_bytes)``."""
    chunk_size_bytes: int
    """Data bytes in each chunk but the last."""
    total_bytes: int
    """Data bytes of the whole frame."""
    frame_crc32: int
    """CRC-32 of the whole frame's data."""
    frequency_hz: float
    """Modulation frequency synthesized during the exposure, Hz."""
    integration_cycles: int
    """Integration time, reference-clock cycles."""
    temperature_mc: int
    """Sensor temperature at the end of the exposure, milli-degrees Celsius."""
    timestamp_us: int
    """Board time at the start of the exposure, microseconds since power-on."""
    integration_time_us: float
    """Integration time, microseconds."""
    width: int
    """Pixels per row."""
    height: int
    """Rows."""
    buckets: int
    """Correlation buckets N; bucket ``q`` samples the phase ``2 pi q / N``."""
    bytes_per_sample: int
    """Bytes per sample (2 for the 16-bit ADC)."""
    phase_shift_steps: int = 0
    """Phase shift of the exposure, PLL steps of ``2 pi / (8 C)`` (0: none; reserved
    in 1.0)."""
    window: tuple[int, int, int, int] | None = None
    """Readout window of the frame, ``(x0, x1, y0, y1)`` in sensor pixels, half-open
    (protocol 1.2): bytes 64-71 of the reply, sent only for a frame read out through
    a window smaller than the sensor.  None: the whole sensor (a 64-byte reply)."""

    #: The four u16 of the window that follow the 64 bytes of 1.1.
    _WINDOW: ClassVar[struct.Struct] = struct.Struct("<HHHH")

    def pack(self) -> bytes:
        values = [getattr(self, f.name) for f in fields(self)][:-1]
        try:
            base = self._STRUCT.pack(*values)
            return base if self.window is None else base + self._WINDOW.pack(*self.window)
        except (struct.error, TypeError) as exc:
            raise ProtocolError(f"cannot encode FrameHeader{tuple(values)} window {self.window}: {exc}") from exc

    @classmethod
    def unpack(cls, payload: bytes | bytearray | memoryview) -> Self:
        size = cls._STRUCT.size
        if len(payload) not in (size, size + cls._WINDOW.size):
            raise ProtocolError(
                f"FrameHeader payload must be {size} bytes ({size + cls._WINDOW.size} with a window), "
                f"got {len(payload)}"
            )
        values = list(cls._STRUCT.unpack(payload[:size]))
        values.append(cls._WINDOW.unpack(payload[size:]) if len(payload) > size else None)
        return cls(*values)

    @classmethod
    def size(cls) -> int:
        """The payload size without a window, bytes (72 with one)."""
        return cls._STRUCT.size


@dataclass(frozen=True, slots=True)
class ChunkRequest(_Fixed):
    """READ_CHUNK request (8 bytes)."""

    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<IH2x")

    frame_counter: int
    """Counter of the frame."""
    chunk_index: int
    """Index of the chunk, ``0..chunk_count - 1``."""


#: Payload class of each request type that has one (IDENTIFY and TRIGGER are empty).
REQUEST_PAYLOADS: dict[PacketType, type] = {
    PacketType.READ_REG: RegisterAddress,
    PacketType.WRITE_REG: RegisterValue,
    PacketType.SET_FREQUENCY: SetFrequencyRequest,
    PacketType.SET_INTEGRATION: SetIntegrationRequest,
    PacketType.STATUS: StatusRequest,
    PacketType.READ_FRAME_HEADER: FrameRequest,
    PacketType.READ_CHUNK: ChunkRequest,
}

#: Payload class of each reply type.
REPLY_PAYLOADS: dict[PacketType, type] = {
    PacketType.IDENTIFY_REPLY: IdentifyReply,
    PacketType.READ_REG_REPLY: RegisterValue,
    PacketType.WRITE_REG_REPLY: RegisterValue,
    PacketType.SET_FREQUENCY_REPLY: SetFrequencyReply,
    PacketType.SET_INTEGRATION_REPLY: SetIntegrationReply,
    PacketType.TRIGGER_REPLY: TriggerReply,
    PacketType.STATUS_REPLY: StatusReply,
    PacketType.READ_FRAME_HEADER_REPLY: FrameHeader,
    PacketType.READ_CHUNK_REPLY: ChunkReply,
    PacketType.ERROR: ErrorReply,
}
