"""Packet framing: header, CRCs, encoder and the streaming decoder.

A packet on the wire (all integers little-endian)::

    offset  size  field
    0       2     sync      0xA5 0x5A
    2       1     version   protocol major version
    3       1     type      PacketType
    4       2     seq       sequence number (u16)
    6       2     length    payload bytes, 0..MAX_PAYLOAD_BYTES
    8       2     hcrc      CRC-16/CCITT-FALSE of bytes 0..7
    10      n     payload
    10+n    4     crc       CRC-32 (ISO-HDLC, as zlib.crc32) of bytes 0..9+n

The header check lets a reader reject a bogus length from garbage at once, without
waiting for bytes that never come.  The decoder does no I/O; both the driver and the
emulator feed it bytes.
"""

from __future__ import annotations

import binascii
import struct
import zlib
from dataclasses import dataclass

from mpitof.errors import ProtocolError
from mpitof.protocol.codes import PROTOCOL_VERSION

#: The two bytes every packet starts with.
SYNC = b"\xa5\x5a"
#: Bytes before the payload.
HEADER_SIZE = 10
#: Bytes after the payload (the CRC-32).
TRAILER_SIZE = 4
#: Largest payload a packet may carry; a header announcing more is invalid.
MAX_PAYLOAD_BYTES = 61440
#: Largest packet on the wire.
MAX_PACKET_BYTES = HEADER_SIZE + MAX_PAYLOAD_BYTES + TRAILER_SIZE
#: Largest sequence number; the host counts modulo ``MAX_SEQ + 1``.
MAX_SEQ = 0xFFFF

_HEADER = struct.Struct("<2sBBHHH")
_HEADER_BODY = struct.Struct("<2sBBHH")
_CRC32 = struct.Struct("<I")
_SYNC0 = SYNC[0]


def crc16_ccitt(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE of ``data``: polynomial 0x1021, initial 0xFFFF, no reflection.

    The check value of ``b"123456789"`` is 0x29B1.
    """
    return binascii.crc_hqx(data, 0xFFFF)


def crc32(data: bytes | bytearray | memoryview, start: int = 0) -> int:
    """CRC-32/ISO-HDLC of ``data`` (zlib's); ``start`` continues an earlier CRC."""
    return zlib.crc32(data, start)


@dataclass(frozen=True, slots=True)
class PacketHeader:
    """The fields of a packet header that passed its header check."""

    version: int
    """Protocol major version of the sender."""
    type: int
    """Packet type (usually a :class:`~mpitof.protocol.codes.PacketType`)."""
    seq: int
    """Sequence number, 0..65535."""
    length: int
    """Payload length, bytes."""


@dataclass(frozen=True, slots=True)
class Packet:
    """A packet whose header check and CRC-32 both passed."""

    type: int
    """Packet type (usually a :class:`~mpitof.protocol.codes.PacketType`)."""
    seq: int
    """Sequence number, 0..65535."""
    payload: bytes
    """The payload, at most :data:`MAX_PAYLOAD_BYTES` bytes."""
    version: int = PROTOCOL_VERSION
    """Protocol major version of the sender."""

    def encode(self) -> bytes:
        """The packet's bytes on the wire (see :func:`encode_packet`)."""
        return encode_packet(self.type, self.seq, self.payload, version=self.version)


@dataclass(frozen=True, slots=True)
class DamagedPacket:
    """A packet whose header was valid but whose CRC-32 failed.

    Its header can be trusted (it passed its own check), so a board can answer
    ``BAD_CRC`` to the right sequence number and a host can retry at once.
    """

    header: PacketHeader
    """The packet's header."""


def encode_packet(
    packet_type: int,
    seq: int,
    payload: bytes | bytearray | memoryview = b"",
    *,
    version: int = PROTOCOL_VERSION,
) -> bytes:
    """Frame one packet.

    Parameters
    ----------
    packet_type : int
        Packet type, 0..255.
    seq : int
        Sequence number, 0..65535.
    payload : bytes-like
        At most :data:`MAX_PAYLOAD_BYTES` bytes.
    version : int, optional
        Protocol major version, 0..255.

    Returns
    -------
    bytes
        ``HEADER_SIZE + len(payload) + TRAILER_SIZE`` bytes.

    Raises
    ------
    ProtocolError
        If a field is out of its range.
    """
    if not 0 <= packet_type <= 0xFF:
        raise ProtocolError(f"packet type {packet_type} outside 0..255")
    if not 0 <= seq <= MAX_SEQ:
        raise ProtocolError(f"sequence number {seq} outside 0..{MAX_SEQ}")
    if not 0 <= version <= 0xFF:
        raise ProtocolError(f"protocol version {version} outside 0..255")
    length = len(payload)
    if length > MAX_PAYLOAD_BYTES:
        raise ProtocolError(
            f"payload of {length} bytes exceeds the maximum of {MAX_PAYLOAD_BYTES} bytes"
        )
    return _encode(packet_type, seq, payload, version)


def _encode(packet_type: int, seq: int, payload: bytes | bytearray | memoryview, version: int) -> bytes:
    body = _HEADER_BODY.pack(SYNC, version, packet_type, seq, len(payload))
    header = body + crc16_ccitt(body).to_bytes(2, "little")
    crc = zlib.crc32(payload, zlib.crc32(header))
    return b"".join((header, payload, _CRC32.pack(crc)))


def parse_header(data: bytes | bytearray | memoryview) -> PacketHeader | None:
    """Parse the first :data:`HEADER_SIZE` bytes of ``data`` as a header.

    Returns ``None`` if they are not a valid header: wrong sync, failed header check
    or a length above :data:`MAX_PAYLOAD_BYTES`.  Never raises on bytes of at least
    ``HEADER_SIZE``; raises :class:`ProtocolError` if fewer are given.
    """
    if len(data) < HEADER_SIZE:
        raise ProtocolError(f"a header needs {HEADER_SIZE} bytes, got {len(data)}")
    return _parse_header(data, 0)


def _parse_header(buf: bytes | bytearray | memoryview, pos: int) -> PacketHeader | None:
    sync, version, ptype, seq, length, hcrc = _HEADER.unpack_from(buf, pos)
    if sync != SYNC or length > MAX_PAYLOAD_BYTES:
        return None
    with memoryview(buf) as view:
        if crc16_ccitt(view[pos : pos + HEADER_SIZE - 2]) != hcrc:
            return None
    return PacketHeader(version=version, type=ptype, seq=seq, length=length)


class Decoder:
    """Streaming packet decoder: bytes in, packets out, resync after garbage.

    Feed it whatever arrives, in pieces of any size.  It scans for the sync marker
    (with ``bytes.find``), checks the header, waits for the rest of the packet,
    checks the CRC-32, and returns every complete packet.  Bytes that cannot start a
    valid packet are skipped and counted.  It never raises on any input, and it
    never buffers more than one incomplete packet (at most :data:`MAX_PACKET_BYTES`
    bytes) between calls.

    Attributes
    ----------
    packets : int
        Valid packets returned so far.
    skipped_bytes : int
        Bytes discarded while hunting for a packet start.
    resyncs : int
        Times the decoder lost the packet boundary and hunted for the next sync
        (one per run of skipped bytes).
    header_errors : int
        Sync markers followed by an invalid header.
    crc_errors : int
        Packets with a valid header and a failed CRC-32 (returned as
        :class:`DamagedPacket`).
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._hunting = False
        self.packets = 0
        self.skipped_bytes = 0
        self.resyncs = 0
        self.header_errors = 0
        self.crc_errors = 0

    @property
    def buffered(self) -> int:
        """Bytes held back as the start of an incomplete packet."""
        return len(self._buf)

    def clear(self) -> int:
        """Forget the buffered bytes (they are not counted as skipped); return how many."""
        n = len(self._buf)
        self._buf.clear()
        return n

    def bytes_needed(self) -> int:
        """The fewest further bytes that could complete the next packet (at least 1).

        A reader that asks its transport for exactly this many bytes never reads
        past the end of a well-formed packet.
        """
        buf = self._buf
        n = len(buf)
        if n < HEADER_SIZE:
            return HEADER_SIZE - n
        header = _parse_header(buf, 0)
        if header is None:  # cannot happen after feed(); be safe
            return 1
        return max(1, HEADER_SIZE + header.length + TRAILER_SIZE - n)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Packet | DamagedPacket]:
        """Add bytes; return the packets they complete, in order.

        Returns
        -------
        list of Packet or DamagedPacket
            Valid packets, and a :class:`DamagedPacket` for each packet whose header
            was valid but whose CRC-32 failed (its bytes after the sync are then
            scanned again, so a packet hidden behind a corrupted one is still found).
        """
        buf = self._buf
        buf += data
        out: list[Packet | DamagedPacket] = []
        pos = 0
        end_buf = len(buf)
        while pos < end_buf:
            start = buf.find(SYNC, pos)
            if start < 0:
                # Keep a trailing first sync byte: the second may come next.
                keep = 1 if buf[end_buf - 1] == _SYNC0 else 0
                self._skip(end_buf - keep - pos)
                pos = end_buf - keep
                break
            if start > pos:
                self._skip(start - pos)
                pos = start
            if end_buf - pos < HEADER_SIZE:
                break
            header = _parse_header(buf, pos)
            if header is None:
                self.header_errors += 1
                self._skip(1)
                pos += 1
                continue
            stop = pos + HEADER_SIZE + header.length + TRAILER_SIZE
            if stop > end_buf:
                break
            (crc,) = _CRC32.unpack_from(buf, stop - TRAILER_SIZE)
            with memoryview(buf) as view:
                ok = zlib.crc32(view[pos : stop - TRAILER_SIZE]) == crc
            if not ok:
                self.crc_errors += 1
                out.append(DamagedPacket(header))
                self._skip(1)
                pos += 1
                continue
            out.append(
                Packet(
                    type=header.type,
                    seq=header.seq,
                    payload=bytes(buf[pos + HEADER_SIZE : stop - TRAILER_SIZE]),
                    version=header.version,
                )
            )
            self.packets += 1
            self._hunting = False
            pos = stop
        del buf[:pos]
        return out

    def _skip(self, n: int) -> None:
        if n <= 0:
            return
        if not self._hunting:
            self._hunting = True
            self.resyncs += 1
        self.skipped_bytes += n
