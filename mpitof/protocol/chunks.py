"""Frame readout in chunks: splitting a frame on the board, reassembling it on the host.

A frame's data (``total_bytes``) is cut into ``chunk_count`` chunks of
``chunk_size_bytes`` each, the last one possibly shorter.  Chunk ``i`` covers bytes
``[i * chunk_size_bytes, min((i + 1) * chunk_size_bytes, total_bytes))``.  Each chunk
travels in its own READ_CHUNK reply, protected by the packet CRC-32; the frame
header's ``frame_crc32`` protects the reassembled whole.
"""

from __future__ import annotations

import zlib

from mpitof.errors import ProtocolError
from mpitof.protocol.messages import FrameHeader
from mpitof.protocol.variable import ChunkReply


def chunk_count(total_bytes: int, chunk_size_bytes: int) -> int:
    """Number of chunks of a frame: ``ceil(total_bytes / chunk_size_bytes)``.

    Raises
    ------
    ProtocolError
        If ``chunk_size_bytes`` is not positive or ``total_bytes`` is negative.
    """
    if chunk_size_bytes <= 0:
        raise ProtocolError(f"chunk size must be positive, got {chunk_size_bytes}")
    if total_bytes < 0:
        raise ProtocolError(f"frame size must not be negative, got {total_bytes}")
    return -(-total_bytes // chunk_size_bytes)


def chunk_bounds(index: int, total_bytes: int, chunk_size_bytes: int) -> tuple[int, int]:
    """Byte range ``(start, stop)`` of chunk ``index`` in the frame data.

    Raises
    ------
    ProtocolError
        If ``index`` is not in ``0..chunk_count - 1``.
    """
    count = chunk_count(total_bytes, chunk_size_bytes)
    if not 0 <= index < count:
        raise ProtocolError(f"chunk index {index} outside 0..{count - 1}")
    start = index * chunk_size_bytes
    return start, min(start + chunk_size_bytes, total_bytes)


class FrameAssembler:
    """Collects the chunks of one frame, in any order, and checks the result.

    Parameters
    ----------
    header : FrameHeader
        The frame's header, as read with READ_FRAME_HEADER.

    Raises
    ------
    ProtocolError
        If the header is inconsistent (chunk count, sizes or geometry).
    """

    def __init__(self, header: FrameHeader):
        expected_total = header.width * header.height * header.buckets * header.bytes_per_sample
        if header.total_bytes != expected_total:
            raise ProtocolError(
                f"frame {header.frame_counter}: header says {header.total_bytes} bytes but "
                f"{header.buckets}x{header.height}x{header.width} samples of "
                f"{header.bytes_per_sample} bytes make {expected_total}"
            )
        count = chunk_count(header.total_bytes, header.chunk_size_bytes)
        if header.chunk_count != count:
            raise ProtocolError(
                f"frame {header.frame_counter}: header says {header.chunk_count} chunks but "
                f"{header.total_bytes} bytes in chunks of {header.chunk_size_bytes} make {count}"
            )
        self.header = header
        self._data = bytearray(header.total_bytes)
        self._have = [False] * count

    def missing(self) -> list[int]:
        """Indices of the chunks not yet added, ascending."""
        return [i for i, have in enumerate(self._have) if not have]

    @property
    def complete(self) -> bool:
        """True once every chunk has been added."""
        return all(self._have)

    def add(self, chunk: ChunkReply) -> None:
        """Store one chunk (adding the same chunk again overwrites it).

        Raises
        ------
        ProtocolError
            If the chunk belongs to another frame, or its index, offset or length
            does not match the header.
        """
        header = self.header
        if chunk.frame_counter != header.frame_counter:
            raise ProtocolError(
                f"chunk of frame {chunk.frame_counter} offered to frame {header.frame_counter}"
            )
        start, stop = chunk_bounds(chunk.chunk_index, header.total_bytes, header.chunk_size_bytes)
        if chunk.offset_bytes != start or len(chunk.data) != stop - start:
            raise ProtocolError(
                f"frame {header.frame_counter} chunk {chunk.chunk_index}: expected bytes "
                f"{start}..{stop}, got {len(chunk.data)} bytes at offset {chunk.offset_bytes}"
            )
        self._data[start:stop] = chunk.data
        self._have[chunk.chunk_index] = True

    def result(self) -> bytearray:
        """The whole frame's data, once complete and its CRC-32 checked.

        Raises
        ------
        ProtocolError
            If chunks are missing or the data does not match ``frame_crc32``.
        """
        missing = self.missing()
        if missing:
            raise ProtocolError(f"frame {self.header.frame_counter}: chunks {missing} missing")
        crc = zlib.crc32(self._data)
        if crc != self.header.frame_crc32:
            raise ProtocolError(
                f"frame {self.header.frame_counter}: frame CRC-32 0x{crc:08X} does not match "
                f"the header's 0x{self.header.frame_crc32:08X}"
            )
        return self._data


def split_frame(data: bytes | bytearray | memoryview, chunk_size_bytes: int) -> list[memoryview]:
    """Cut frame data into its chunks (zero-copy views), as the board serves them.

    Raises
    ------
    ProtocolError
        If ``chunk_size_bytes`` is not positive.
    """
    count = chunk_count(len(data), chunk_size_bytes)
    view = memoryview(data)
    return [view[i * chunk_size_bytes : (i + 1) * chunk_size_bytes] for i in range(count)]
