"""Payloads of variable length: a fixed prefix, then the data of a READ_CHUNK reply
or the text of an ERROR reply (little-endian, no padding between fields).

The fixed-size layouts and the payload class of each packet type are in
:mod:`mpitof.protocol.messages`, which re-exports these two classes.
``docs/protocol.md`` has the byte tables.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import ClassVar

from mpitof.errors import ProtocolError
from mpitof.protocol.codes import ErrorCode, PacketType
from mpitof.protocol.framing import MAX_PAYLOAD_BYTES

#: Longest human-readable message in an ERROR reply, bytes of UTF-8.
MAX_ERROR_MESSAGE_BYTES = 240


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
