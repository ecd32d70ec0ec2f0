"""Numbers of the wire protocol: packet types, error codes, registers, states, flags.

Every value here is part of the protocol (``docs/protocol.md``): changing one breaks
firmware compatibility and needs a new protocol version.
"""

from __future__ import annotations

import enum
import struct

#: Major protocol version, sent in every packet header.  A host refuses a board
#: whose major version differs from its own.
PROTOCOL_VERSION = 1
#: Minor protocol version, reported by IDENTIFY.  Minor versions only add things a
#: host of the same major version may ignore.  1.1 added the phase shift
#: (PHASE_SHIFT_STEPS, PHASE_STEPS_PER_PERIOD) and N-bucket sampling (BUCKETS);
#: 1.2 the readout window (WINDOW_X, WINDOW_Y); 1.3 the lens intrinsics (LENS_FX..LENS_K3).
PROTOCOL_MINOR_VERSION = 3

#: Bit set in a packet type to mark the reply to the request of the same low bits.
REPLY_BIT = 0x80


class PacketType(enum.IntEnum):
    """The ``type`` byte of the packet header.

    Requests (host to board) are ``0x01..0x7F``; the reply to a request has the same
    value with :data:`REPLY_BIT` set; :attr:`ERROR` is the reply to any request the
    board refuses.
    """

    IDENTIFY = 0x01
    READ_REG = 0x02
    WRITE_REG = 0x03
    SET_FREQUENCY = 0x04
    SET_INTEGRATION = 0x05
    TRIGGER = 0x06
    STATUS = 0x07
    READ_FRAME_HEADER = 0x08
    READ_CHUNK = 0x09

    IDENTIFY_REPLY = 0x81
    READ_REG_REPLY = 0x82
    WRITE_REG_REPLY = 0x83
    SET_FREQUENCY_REPLY = 0x84
    SET_INTEGRATION_REPLY = 0x85
    TRIGGER_REPLY = 0x86
    STATUS_REPLY = 0x87
    READ_FRAME_HEADER_REPLY = 0x88
    READ_CHUNK_REPLY = 0x89

    ERROR = 0xFF


#: The request types, in their numeric order.
REQUEST_TYPES = tuple(t for t in PacketType if t < REPLY_BIT)

#: Requests that change the board's state.  The board answers a retransmission of
#: the last one of these from its reply cache instead of executing it again.
STATE_CHANGING_REQUESTS = frozenset(
    {PacketType.WRITE_REG, PacketType.SET_FREQUENCY, PacketType.SET_INTEGRATION, PacketType.TRIGGER}
)


def reply_type(request: int) -> PacketType:
    """Return the reply type of a request type.

    Raises
    ------
    ValueError
        If ``request`` is not a request type of this protocol.
    """
    if request not in _REQUEST_VALUES:
        raise ValueError(f"0x{request:02X} is not a request type")
    return PacketType(request | REPLY_BIT)


_REQUEST_VALUES = frozenset(int(t) for t in REQUEST_TYPES)


class ErrorCode(enum.IntEnum):
    """The ``code`` byte of an ERROR reply."""

    BAD_CRC = 0x01
    """The request's header was valid but its CRC-32 was not."""
    UNKNOWN_COMMAND = 0x02
    """The packet type is not a request this board knows."""
    BAD_LENGTH = 0x03
    """The payload length is wrong for this request type."""
    OUT_OF_RANGE = 0x04
    """An argument is outside its allowed range (the message gives the range)."""
    BUSY = 0x05
    """An exposure is running; the request must wait until it completes."""
    NO_SUCH_FRAME = 0x06
    """The frame counter names no frame in the board's frame buffer."""
    NO_SUCH_CHUNK = 0x07
    """The chunk index is not below the frame's chunk count."""
    BAD_ADDRESS = 0x08
    """No register at this address."""
    READ_ONLY = 0x09
    """The register cannot be written."""
    BAD_VERSION = 0x0A
    """The header's protocol version is not the board's; the reply carries the board's."""
    NOT_CONFIGURED = 0x0B
    """TRIGGER before a frequency was set since power-on."""
    INTERNAL = 0x0C
    """The board failed internally (sensor readout, PLL lock)."""


class BoardState(enum.IntEnum):
    """The ``state`` byte of a STATUS reply."""

    IDLE = 0
    """No exposure running and no frame in the buffer."""
    EXPOSING = 1
    """An exposure is running."""
    READY = 2
    """No exposure running; at least one completed frame is in the buffer."""


class StatusFlag(enum.IntFlag):
    """The ``flags`` byte of a STATUS reply (bits stay set until cleared by CONTROL)."""

    PLL_UNLOCKED = 0x01
    """The modulation PLL lost lock during the last exposure."""
    OVER_TEMPERATURE = 0x02
    """The sensor temperature exceeded 70 degrees C."""
    FRAME_OVERWRITTEN = 0x04
    """A completed frame left the buffer before any chunk of it was read."""
    POWER_ON = 0x08
    """The board was powered on or reset since the flags were last cleared."""


class BoardFlag(enum.IntFlag):
    """The ``flags`` field of the IDENTIFY reply."""

    EMULATOR = 0x0001
    """The board is the software emulator, not hardware."""
    PHASE_SHIFT = 0x0002
    """The board has PHASE_SHIFT_STEPS and PHASE_STEPS_PER_PERIOD (protocol 1.1)."""
    BUCKETS = 0x0004
    """The board has the BUCKETS register; IDENTIFY's ``bucket_counts`` lists what it takes (1.1)."""
    WINDOW = 0x0008
    """The board reads out a window of the sensor (WINDOW_X, WINDOW_Y; protocol 1.2)."""
    LENS = 0x0010
    """The board reports its lens intrinsics (LENS_FX..LENS_K3; protocol 1.3)."""


class Register(enum.IntEnum):
    """Register addresses (16 bits; every register holds 32 bits)."""

    FIRMWARE_VERSION = 0x0000
    PROTOCOL_VERSION = 0x0001
    BOARD_FLAGS = 0x0002
    BOOT_ID = 0x0003
    CONTROL = 0x0010
    STATUS = 0x0011
    LAST_FRAME_COUNTER = 0x0012
    TEMPERATURE_MC = 0x0013
    UPTIME_MS = 0x0014
    FREQUENCY_INDEX = 0x0020
    PLL_M = 0x0021
    PLL_N = 0x0022
    PLL_C = 0x0023
    PHASE_SHIFT_STEPS = 0x0024
    PHASE_STEPS_PER_PERIOD = 0x0025
    INTEGRATION_CYCLES = 0x0030
    BUCKETS = 0x0031
    WINDOW_X = 0x0032
    WINDOW_Y = 0x0033
    SCRATCH = 0x0040
    LENS_FX = 0x0050
    LENS_FY = 0x0051
    LENS_CX = 0x0052
    LENS_CY = 0x0053
    LENS_K1 = 0x0054
    LENS_K2 = 0x0055
    LENS_K3 = 0x0056


#: Registers a host may write; all others are read-only.
WRITABLE_REGISTERS = frozenset(
    {
        Register.CONTROL,
        Register.FREQUENCY_INDEX,
        Register.PHASE_SHIFT_STEPS,
        Register.INTEGRATION_CYCLES,
        Register.BUCKETS,
        Register.WINDOW_X,
        Register.WINDOW_Y,
        Register.SCRATCH,
    }
)

#: Registers that protocol 1.1 added (a 1.0 board answers BAD_ADDRESS to them).
MINOR_1_REGISTERS = frozenset({Register.PHASE_SHIFT_STEPS, Register.PHASE_STEPS_PER_PERIOD, Register.BUCKETS})
#: Registers that protocol 1.2 added (a 1.0 or 1.1 board answers BAD_ADDRESS to them).
MINOR_2_REGISTERS = frozenset({Register.WINDOW_X, Register.WINDOW_Y})
#: The lens registers of protocol 1.3, in the order fx, fy, cx, cy, k1, k2, k3: each
#: holds an IEEE 754 single (float32) as its 32 bits (:func:`pack_float`).
LENS_REGISTERS = (
    Register.LENS_FX,
    Register.LENS_FY,
    Register.LENS_CX,
    Register.LENS_CY,
    Register.LENS_K1,
    Register.LENS_K2,
    Register.LENS_K3,
)
#: Registers that protocol 1.3 added (an older board answers BAD_ADDRESS to them).
MINOR_3_REGISTERS = frozenset(LENS_REGISTERS)


def pack_float(value: float) -> int:
    """A register value holding ``value`` as an IEEE 754 single (little-endian bits)."""
    return int(struct.unpack("<I", struct.pack("<f", float(value)))[0])


def unpack_float(value: int) -> float:
    """The float32 a register value holds (:func:`pack_float`)."""
    return float(struct.unpack("<f", struct.pack("<I", int(value) & 0xFFFFFFFF))[0])


def pack_span(start: int, stop: int) -> int:
    """A WINDOW_X or WINDOW_Y value: the half-open span ``start..stop``, ``start | stop << 16``."""
    return (int(start) & 0xFFFF) | (int(stop) & 0xFFFF) << 16


def unpack_span(value: int) -> tuple[int, int]:
    """``(start, stop)`` of a WINDOW_X or WINDOW_Y value."""
    return int(value) & 0xFFFF, int(value) >> 16 & 0xFFFF


class Control(enum.IntFlag):
    """Bits of the CONTROL register (self-clearing: it always reads back 0)."""

    TRIGGER = 0x0001
    """Start an exposure, as the TRIGGER request does."""
    CLEAR_FLAGS = 0x0002
    """Clear every STATUS flag."""
    SOFT_RESET = 0x0004
    """Reset the board after the WRITE_REG reply has been sent (as a power cycle)."""
