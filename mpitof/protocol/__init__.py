"""The wire protocol between the host and the board: a pure codec, no I/O.

Both :class:`mpitof.driver.Camera` and the emulated board
(:mod:`mpitof.emulator.board`) use this package; it is the single definition of
the bytes on the wire, documented in ``docs/protocol.md``.

- :mod:`.framing`: packet header, CRCs, :func:`encode_packet`, :class:`Decoder`;
- :mod:`.codes`: packet types, error codes, registers, states and flags;
- :mod:`.messages`: the fixed-size payload layouts and the payload class of each
  packet type;
- :mod:`.variable`: the variable-length payloads (READ_CHUNK and ERROR replies);
- :mod:`.chunks`: cutting a frame into chunks and reassembling it;
- :mod:`.sampling`: the phase-step and bucket-count arithmetic of protocol 1.1.

Protocol 1.2's readout window is two registers (:func:`pack_span`) and the
frame header's window (:attr:`FrameHeader.window`).  Protocol 1.3's lens
intrinsics are read-only registers holding float32 bits (:func:`unpack_float`).
"""

from mpitof.protocol.chunks import FrameAssembler, chunk_bounds, chunk_count, split_frame
from mpitof.protocol.codes import (
    LENS_REGISTERS,
    MINOR_1_REGISTERS,
    MINOR_2_REGISTERS,
    MINOR_3_REGISTERS,
    PROTOCOL_MINOR_VERSION,
    PROTOCOL_VERSION,
    REPLY_BIT,
    REQUEST_TYPES,
    STATE_CHANGING_REQUESTS,
    WRITABLE_REGISTERS,
    BoardFlag,
    BoardState,
    Control,
    ErrorCode,
    PacketType,
    Register,
    StatusFlag,
    pack_float,
    pack_span,
    reply_type,
    unpack_float,
    unpack_span,
)
from mpitof.protocol.framing import (
    HEADER_SIZE,
    MAX_PACKET_BYTES,
    MAX_PAYLOAD_BYTES,
    MAX_SEQ,
    SYNC,
    TRAILER_SIZE,
    DamagedPacket,
    Decoder,
    Packet,
    PacketHeader,
    crc16_ccitt,
    crc32,
    encode_packet,
    parse_header,
)
from mpitof.protocol.messages import (
    MAX_STATUS_WAIT_US,
    REPLY_PAYLOADS,
    REQUEST_PAYLOADS,
    SERIAL_NUMBER_BYTES,
    ChunkRequest,
    FrameHeader,
    FrameRequest,
    IdentifyReply,
    RegisterAddress,
    RegisterValue,
    SetFrequencyReply,
    SetFrequencyRequest,
    SetIntegrationReply,
    SetIntegrationRequest,
    StatusReply,
    StatusRequest,
    TriggerReply,
)
from mpitof.protocol.sampling import (
    DEFAULT_BUCKETS,
    PHASE_STEPS_PER_VCO_PERIOD,
    bucket_counts,
    bucket_mask,
    phase_shift_rad,
    steps_per_period,
)
from mpitof.protocol.variable import MAX_ERROR_MESSAGE_BYTES, ChunkReply, ErrorReply

__all__ = [
    "BoardFlag",
    "BoardState",
    "ChunkReply",
    "ChunkRequest",
    "Control",
    "DEFAULT_BUCKETS",
    "DamagedPacket",
    "Decoder",
    "ErrorCode",
    "ErrorReply",
    "FrameAssembler",
    "FrameHeader",
    "FrameRequest",
    "HEADER_SIZE",
    "IdentifyReply",
    "MAX_ERROR_MESSAGE_BYTES",
    "MAX_PACKET_BYTES",
    "MAX_PAYLOAD_BYTES",
    "MAX_SEQ",
    "MAX_STATUS_WAIT_US",
    "MINOR_1_REGISTERS",
    "LENS_REGISTERS",
    "MINOR_2_REGISTERS",
    "MINOR_3_REGISTERS",
    "PHASE_STEPS_PER_VCO_PERIOD",
    "PROTOCOL_MINOR_VERSION",
    "PROTOCOL_VERSION",
    "Packet",
    "PacketHeader",
    "PacketType",
    "REPLY_BIT",
    "REPLY_PAYLOADS",
    "REQUEST_PAYLOADS",
    "REQUEST_TYPES",
    "Register",
    "RegisterAddress",
    "RegisterValue",
    "SERIAL_NUMBER_BYTES",
    "STATE_CHANGING_REQUESTS",
    "SYNC",
    "SetFrequencyReply",
    "SetFrequencyRequest",
    "SetIntegrationReply",
    "SetIntegrationRequest",
    "StatusFlag",
    "StatusReply",
    "StatusRequest",
    "TRAILER_SIZE",
    "TriggerReply",
    "WRITABLE_REGISTERS",
    "bucket_counts",
    "bucket_mask",
    "chunk_bounds",
    "chunk_count",
    "crc16_ccitt",
    "crc32",
    "encode_packet",
    "pack_float",
    "pack_span",
    "parse_header",
    "phase_shift_rad",
    "reply_type",
    "split_frame",
    "steps_per_period",
    "unpack_float",
    "unpack_span",
]
