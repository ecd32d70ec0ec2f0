"""Payload layouts of every request and reply (little-endian, no padding between fields).

Each class is one payload: :meth:`pack` gives its bytes, :meth:`unpack` parses them
and raises :class:`~mpitof.errors.ProtocolError` on a wrong length or a field that
cannot be read.  Requests with an empty payload (IDENTIFY, TRIGGER) have no class.
``docs/protocol.md`` has the byte tables.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, fields
from typing import ClassVar, Self

from mpitof.errors import ProtocolError
from mpitof.protocol.codes import ErrorCode, PacketType
from mpitof.protocol.framing import MAX_PAYLOAD_BYTES

#: Bytes of the serial-number field of IDENTIFY (ASCII, NUL-padded).
SERIAL_NUMBER_BYTES = 16
#: Longest human-readable message in an ERROR reply, bytes of UTF-8.
MAX_ERROR_MESSAGE_BYTES = 240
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

    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<BBHI16sHHBBHH2xIIIIIII")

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
    starts at byte ``bytes_per_sample * ((q * height + y) * width + x)``.
    """

    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<IIHHIIIdIiQdHHBB2x")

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
    """Correlation buckets."""
    bytes_per_sample: int
    """Bytes per sample (2 for the 16-bit ADC)."""


@dataclass(frozen=True, slots=True)
class ChunkRequest(_Fixed):
    """READ_CHUNK request (8 bytes)."""

    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<IH2x")

    frame_counter: int
    """Counter of the frame."""
    chunk_index: int
    """Index of the chunk, ``0..chunk_count - 1``."""


_CHUNK_PREFIX = struct.Struct("<IH2xI")


@dataclass(frozen=True, slots=True)
class ChunkReply:
    """READ_CHUNK reply: 12 bytes of prefix, then the chunk's data."""

    frame_counter: int
    """Counter of the frame."""
    chunk_index: int
    """Index of the chunk."""
    offset_bytes: int
    """Offset of the chunk's first byte in the frame data."""
    data: bytes | memoryview
    """The chunk's data bytes."""

    PREFIX_SIZE: ClassVar[int] = _CHUNK_PREFIX.size
    #: Most data bytes one chunk can carry.
    MAX_DATA_BYTES: ClassVar[int] = MAX_PAYLOAD_BYTES - _CHUNK_PREFIX.size

    def pack(self) -> bytes:
        """The payload bytes.

        Raises
        ------
        ProtocolError
            If a field does not fit or the data exceeds :attr:`MAX_DATA_BYTES`.
        """
        if len(self.data) > self.MAX_DATA_BYTES:
            raise ProtocolError(
                f"chunk of {len(self.data)} bytes exceeds the maximum of {self.MAX_DATA_BYTES}"
            )
        try:
            prefix = _CHUNK_PREFIX.pack(self.frame_counter, self.chunk_index, self.offset_bytes)
        except struct.error as exc:
            raise ProtocolError(f"cannot encode ChunkReply prefix: {exc}") from exc
        return prefix + self.data

    @classmethod
    def unpack(cls, payload: bytes | bytearray | memoryview) -> ChunkReply:
        """Parse a payload; ``data`` is a zero-copy view into ``payload``.

        Raises
        ------
        ProtocolError
            If the payload is shorter than the prefix.
        """
        if len(payload) < _CHUNK_PREFIX.size:
            raise ProtocolError(
                f"ChunkReply payload must be at least {_CHUNK_PREFIX.size} bytes, got {len(payload)}"
            )
        frame_counter, chunk_index, offset = _CHUNK_PREFIX.unpack_from(payload)
        return cls(frame_counter, chunk_index, offset, memoryview(payload)[_CHUNK_PREFIX.size :])


_ERROR_PREFIX = struct.Struct("<BB2x")


@dataclass(frozen=True, slots=True)
class ErrorReply:
    """ERROR reply: a code, the refused request's type and a message (4 + n bytes)."""

    code: int
    """:class:`~mpitof.protocol.codes.ErrorCode`."""
    request_type: int
    """Type of the request refused (0 if it could not be read)."""
    message: str = ""
    """Human-readable detail, UTF-8, at most 240 bytes; may be empty."""

    def pack(self) -> bytes:
        """The payload bytes (a longer message is cut at 240 bytes of UTF-8).

        Raises
        ------
        ProtocolError
            If ``code`` or ``request_type`` is outside 0..255.
        """
        text = self.message.encode("utf-8")[:MAX_ERROR_MESSAGE_BYTES]
        try:
            return _ERROR_PREFIX.pack(self.code, self.request_type) + text
        except struct.error as exc:
            raise ProtocolError(f"cannot encode ErrorReply: {exc}") from exc

    @classmethod
    def unpack(cls, payload: bytes | bytearray | memoryview) -> ErrorReply:
        """Parse a payload (a message cut inside a UTF-8 sequence is decoded with
        replacement characters).

        Raises
        ------
        ProtocolError
            If the payload is shorter than 4 bytes.
        """
        if len(payload) < _ERROR_PREFIX.size:
            raise ProtocolError(f"ErrorReply payload must be at least 4 bytes, got {len(payload)}")
        code, request_type = _ERROR_PREFIX.unpack_from(payload)
        message = bytes(payload[_ERROR_PREFIX.size :]).decode("utf-8", errors="replace")
        return cls(code, request_type, message)

    def describe(self) -> str:
        """``"OUT_OF_RANGE (0x04) to SET_FREQUENCY: <message>"``."""
        try:
            name = ErrorCode(self.code).name
        except ValueError:
            name = "unknown error"
        try:
            request = PacketType(self.request_type).name
        except ValueError:
            request = f"request 0x{self.request_type:02X}"
        text = f"{name} (0x{self.code:02X}) to {request}"
        return f"{text}: {self.message}" if self.message else text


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
