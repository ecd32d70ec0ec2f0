"""Fault injection between the emulated board and its link.

:class:`FaultyLink` wraps a :class:`~mpitof.emulator.board.Board` and has the same
three methods (``write``, ``read``, ``reset``), so any emulator server can serve it.
It damages the packets the board sends (and, if asked, those the host sends),
withholds replies, power-cycles the board in the middle of a sweep and unplugs the
USB device, all seeded and deterministic.  A :class:`FaultPlan` says what to do;
it is written in URLs as ``faults=flip:0.01,drop:0.01,stall:0.005,reset_at:30``.

Fault kinds (probabilities are per packet, 0..1):

``flip``
    one bit of the packet flipped, at a random position;
``drop``
    one byte of the packet removed;
``dup``
    one byte of the packet sent twice;
``garbage``
    1..32 random bytes (sometimes holding a false sync marker) sent before the packet;
``stall``
    the packet withheld until the host writes again, i.e. until after it has timed
    out and retried; it then arrives late, before the reply to the retry;
``flip_up``, ``drop_up``, ``dup_up``
    the same damage to the packets the host sends;
``reset_at`` (exposure number N, from 1)
    the board power-cycles right after starting its N-th exposure since it was
    built (once), so that frame and the one before it, not yet read, are lost;
``disconnect_at`` (exposure number N), ``disconnect_s`` (seconds, default 1)
    right after the board starts its N-th exposure, the link drops every byte in
    flight and calls ``on_disconnect(disconnect_s)``; the USB emulator backend sets
    that hook and makes the device vanish for that long.  The board itself keeps
    running (it has its own supply).
"""

from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from mpitof.emulator.board import Board
from mpitof.emulator.clock import Clock
from mpitof.errors import ConfigError
from mpitof.protocol import HEADER_SIZE, SYNC, TRAILER_SIZE, parse_header

#: Most bytes pulled from the board in one go.
_PULL_BYTES = 1 << 24


class FaultPlan(BaseModel):
    """What a :class:`FaultyLink` injects (module docstring: the fault kinds)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    flip: float = Field(default=0.0, ge=0.0, le=1.0)
    """Probability that a board-to-host packet has one bit flipped."""
    drop: float = Field(default=0.0, ge=0.0, le=1.0)
    """Probability that a board-to-host packet loses one byte."""
    dup: float = Field(default=0.0, ge=0.0, le=1.0)
    """Probability that a board-to-host packet has one byte duplicated."""
    garbage: float = Field(default=0.0, ge=0.0, le=1.0)
    """Probability that random bytes precede a board-to-host packet."""
    stall: float = Field(default=0.0, ge=0.0, le=1.0)
    """Probability that a board-to-host packet is withheld until the host writes again."""
    flip_up: float = Field(default=0.0, ge=0.0, le=1.0)
    """Probability that a host-to-board packet has one bit flipped."""
    drop_up: float = Field(default=0.0, ge=0.0, le=1.0)
    """Probability that a host-to-board packet loses one byte."""
    dup_up: float = Field(default=0.0, ge=0.0, le=1.0)
    """Probability that a host-to-board packet has one byte duplicated."""
    reset_at: int | None = Field(default=None, ge=1)
    """The board power-cycles right after starting its N-th exposure (once)."""
    disconnect_at: int | None = Field(default=None, ge=1)
    """The USB device is unplugged right after the board starts its N-th exposure (once)."""
    disconnect_s: float = Field(default=1.0, ge=0.0, le=60.0)
    """How long the device stays unplugged, seconds."""

    @classmethod
    def parse(cls, spec: str) -> FaultPlan:
        """Parse ``"kind:value,kind:value,..."`` (an empty string: no faults).

        Raises
        ------
        ConfigError
            If a kind is unknown (the message lists the valid ones), a value is not
            a number or is out of range, or an item lacks its ``:value``.
        """
        values: dict[str, str] = {}
        for item in (part.strip() for part in spec.split(",")):
            if not item:
                continue
            kind, sep, value = item.partition(":")
            kind = kind.strip()
            if not sep:
                raise ConfigError(f"fault {item!r} needs a value, as in 'flip:0.01'")
            if kind not in cls.model_fields:
                raise ConfigError(
                    f"unknown fault kind {kind!r}; valid kinds: {', '.join(cls.model_fields)}"
                )
            if kind in values:
                raise ConfigError(f"fault kind {kind!r} given twice in {spec!r}")
            values[kind] = value.strip()
        try:
            return cls.model_validate(values)
        except ValidationError as exc:
            problems = "; ".join(
                f"{'.'.join(str(p) for p in err['loc'])}: {err['msg']}" for err in exc.errors()
            )
            raise ConfigError(f"bad fault spec {spec!r}: {problems}") from exc

    @property
    def any_packet_faults(self) -> bool:
        """True if any per-packet fault has a non-zero probability."""
        return any(
            getattr(self, name) > 0.0
            for name in ("flip", "drop", "dup", "garbage", "stall", "flip_up", "drop_up", "dup_up")
        )


@dataclass
class FaultCounters:
    """How many faults a :class:`FaultyLink` has injected."""

    flipped: int = 0
    dropped: int = 0
    duplicated: int = 0
    garbage_bytes: int = 0
    stalled: int = 0
    flipped_up: int = 0
    dropped_up: int = 0
    duplicated_up: int = 0
    resets: int = 0
    disconnects: int = 0


class FaultyLink:
    """A board behind a faulty link: same ``write``/``read``/``reset`` as the board.

    Parameters
    ----------
    board : Board
        The board to wrap.
    plan : FaultPlan
        The faults to inject.
    seed : int, optional
        Seed of the fault positions; the same traffic gets the same faults.
    disconnect_capable : bool, optional
        Whether the transport in front of this link sets :attr:`on_disconnect`.
        Only then may ``plan`` ask for a disconnect.

    Attributes
    ----------
    on_disconnect : callable or None
        Called with the duration in seconds when a disconnect fault fires.  The
        transport layer (USB emulator backend, in-process transport) sets it.
    counters : FaultCounters
        What was injected so far.

    Raises
    ------
    ConfigError
        If the plan asks for a disconnect and ``disconnect_capable`` is false.
    """

    def __init__(
        self, board: Board, plan: FaultPlan, seed: int = 0, *, disconnect_capable: bool = False
    ):
        if plan.disconnect_at is not None and not disconnect_capable:
            raise ConfigError(
                "disconnect faults need the emulator+usb transport (only the USB path can "
                "unplug and re-enumerate the device); drop disconnect_at from the fault spec"
            )
        self.board = board
        self.plan = plan
        self.seed = seed
        self.on_disconnect: Callable[[float], None] | None = None
        self.counters = FaultCounters()
        self._down_rng = random.Random(f"{seed}/down")
        self._up_rng = random.Random(f"{seed}/up")
        self._out = bytearray()
        self._incoming = bytearray()
        self._outgoing = bytearray()
        self._held: list[bytes] = []
        self._reset_done = False
        self._disconnect_done = False
        self._uplink = plan.flip_up > 0 or plan.drop_up > 0 or plan.dup_up > 0

    # -- the board's interface ---------------------------------------------------------

    @property
    def clock(self) -> Clock:
        """The wrapped board's clock."""
        return self.board.clock

    @property
    def serial_number(self) -> str:
        """The wrapped board's serial number."""
        return self.board.serial_number

    def write(self, data: bytes | bytearray | memoryview) -> None:
        """Pass host bytes to the board (damaged if the plan says so)."""
        if self._held:
            for packet in self._held:
                self._out += packet
            self._held.clear()
        if self._uplink:
            self._outgoing += data
            for piece in _split_packets(self._outgoing):
                self.board.write(self._damage_up(piece))
        else:
            self.board.write(data)
        self._pull()
        self._fire_frame_faults()

    def read(self, max_bytes: int) -> bytes:
        """Return up to ``max_bytes`` bytes of the (damaged) board output."""
        self._pull()
        if max_bytes <= 0 or not self._out:
            return b""
        chunk = bytes(self._out[:max_bytes])
        del self._out[:max_bytes]
        return chunk

    def reset(self) -> None:
        """Power-cycle the board and drop every byte in flight."""
        self.board.reset()
        self._drop_in_flight()

    # -- internals ---------------------------------------------------------------------

    def _drop_in_flight(self) -> None:
        self._out.clear()
        self._incoming.clear()
        self._outgoing.clear()
        self._held.clear()

    def _pull(self) -> None:
        data = self.board.read(_PULL_BYTES)
        if not data:
            return
        self._incoming += data
        for piece in _split_packets(self._incoming):
            self._damage_down(piece)

    def _damage_down(self, packet: bytes) -> None:
        plan, rng, counters = self.plan, self._down_rng, self.counters
        draws = [rng.random() for _ in range(5)]
        if draws[0] < plan.stall:
            counters.stalled += 1
            self._held.append(packet)
            return
        buf = bytearray(packet)
        if draws[1] < plan.flip:
            _flip(buf, rng)
            counters.flipped += 1
        if draws[2] < plan.drop and len(buf) > 1:
            del buf[rng.randrange(len(buf))]
            counters.dropped += 1
        if draws[3] < plan.dup:
            position = rng.randrange(len(buf))
            buf.insert(position, buf[position])
            counters.duplicated += 1
        if draws[4] < plan.garbage:
            junk = bytearray(rng.randbytes(rng.randint(1, 32)))
            if len(junk) >= 2 and rng.random() < 0.5:
                at = rng.randrange(len(junk) - 1)
                junk[at : at + 2] = SYNC
            counters.garbage_bytes += len(junk)
            self._out += junk
        self._out += buf

    def _damage_up(self, packet: bytes) -> bytes:
        plan, rng, counters = self.plan, self._up_rng, self.counters
        draws = [rng.random() for _ in range(3)]
        if not any(d < p for d, p in zip(draws, (plan.flip_up, plan.drop_up, plan.dup_up), strict=True)):
            return packet
        buf = bytearray(packet)
        if draws[0] < plan.flip_up:
            _flip(buf, rng)
            counters.flipped_up += 1
        if draws[1] < plan.drop_up and len(buf) > 1:
            del buf[rng.randrange(len(buf))]
            counters.dropped_up += 1
        if draws[2] < plan.dup_up:
            position = rng.randrange(len(buf))
            buf.insert(position, buf[position])
            counters.duplicated_up += 1
        return bytes(buf)

    def _fire_frame_faults(self) -> None:
        plan = self.plan
        triggered = self.board.exposures_started
        if plan.reset_at is not None and not self._reset_done and triggered >= plan.reset_at:
            self._reset_done = True
            self.counters.resets += 1
            self.board.reset()
        if (
            plan.disconnect_at is not None
            and not self._disconnect_done
            and triggered >= plan.disconnect_at
        ):
            self._disconnect_done = True
            self.counters.disconnects += 1
            self._drop_in_flight()
            if self.on_disconnect is None:
                raise ConfigError(
                    "disconnect faults need the emulator+usb transport: nothing set on_disconnect"
                )
            self.on_disconnect(plan.disconnect_s)

    def __repr__(self) -> str:
        return f"<FaultyLink {self.plan!r} around {self.board!r}>"


def _flip(buf: bytearray, rng: random.Random) -> None:
    buf[rng.randrange(len(buf))] ^= 1 << rng.randrange(8)


def _split_packets(buf: bytearray) -> list[bytes]:
    """Cut the whole packets off the front of ``buf`` (clean traffic, packet-aligned).

    Bytes that cannot start a valid packet (host-side garbage) are passed on as one
    piece, up to the next sync marker; an incomplete packet stays in ``buf``.
    """
    pieces: list[bytes] = []
    pos = 0
    n = len(buf)
    while pos < n:
        start = buf.find(SYNC, pos)
        if start < 0:
            keep = 1 if buf[n - 1] == SYNC[0] else 0
            if n - keep > pos:
                pieces.append(bytes(buf[pos : n - keep]))
            pos = n - keep
            break
        if start > pos:
            pieces.append(bytes(buf[pos:start]))
            pos = start
        if n - pos < HEADER_SIZE:
            break
        header = parse_header(bytes(buf[pos : pos + HEADER_SIZE]))
        if header is None:
            nxt = buf.find(SYNC, pos + 1)
            stop = n if nxt < 0 else nxt
            pieces.append(bytes(buf[pos:stop]))
            pos = stop
            continue
        stop = pos + HEADER_SIZE + header.length + TRAILER_SIZE
        if stop > n:
            break
        pieces.append(bytes(buf[pos:stop]))
        pos = stop
    del buf[:pos]
    return pieces
