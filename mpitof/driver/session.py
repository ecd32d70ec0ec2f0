"""The request/response session with one board: one request in, its one reply out.

:class:`Session` owns what the wire protocol needs to pair a reply with its
request: the sequence numbers, the packet decoder, the reply timeout, the
retransmission of a request whose reply timed out or arrived damaged (with the
same sequence number, so the board answers it from its reply cache), the
dropping of stale replies, the resync after garbage, the mapping of an ERROR
reply to a typed error, and the session's counters.  When the link itself
fails it asks its :class:`LinkRecovery` (:mod:`mpitof.driver.recovery`) to
re-open it and sends the request again.

It knows nothing of settings, frames or board resets: those layers
(:mod:`.settings`, :mod:`.readout`, :mod:`.recovery`) send their requests through it.
"""

from __future__ import annotations

import time
from typing import Literal, Protocol, TypeVar, overload

from mpitof import errors
from mpitof.driver.models import Stats
from mpitof.driver.transports.base import Transport
from mpitof.printable import printable
from mpitof.protocol import (
    MAX_SEQ,
    PROTOCOL_VERSION,
    DamagedPacket,
    Decoder,
    ErrorCode,
    ErrorReply,
    Packet,
    PacketType,
    encode_packet,
    reply_type,
)

_R_co = TypeVar("_R_co", covariant=True)
_R = TypeVar("_R")


class Reply(Protocol[_R_co]):
    """A reply payload class (:mod:`mpitof.protocol.messages`): ``unpack(payload)``."""

    def unpack(self, payload: bytes, /) -> _R_co: ...


class LinkRecovery(Protocol):
    """What a session calls when the link fails (:class:`mpitof.driver.recovery.Recovery`)."""

    def reopen(self, cause: errors.TransportError) -> None:
        """Re-open the link, or raise :class:`~mpitof.errors.TransportError`."""

    def verify(self) -> None:
        """After a re-open, once a reply came through: check it is still the same board."""


class Garbled(Exception):
    """A reply to the current request arrived damaged (or the board saw our request damaged)."""


class Session:
    """Requests and replies over one transport.

    Parameters
    ----------
    transport : Transport
        The open byte link; :meth:`close` closes it.
    timeout_s : float
        Time to wait for each reply, seconds (a long-polling STATUS adds its wait).
    retries : int
        Times a request is sent again after a timeout, a damaged reply or a link
        failure.
    first_seq : int
        Sequence number of the first request.

    Attributes
    ----------
    counts : dict of str to int
        The counters of :class:`~mpitof.driver.models.Stats` (without the decoder's
        ``resyncs`` and ``skipped_bytes``); the other layers add theirs here.
    link_recovery : LinkRecovery or None
        Re-opens a failed link; without one a link failure ends the request.
    """

    def __init__(self, transport: Transport, *, timeout_s: float, retries: int, first_seq: int):
        self.transport = transport
        self.timeout_s = timeout_s
        self.retries = retries
        self.counts: dict[str, int] = dict.fromkeys(Stats.model_fields, 0)
        self.link_recovery: LinkRecovery | None = None
        self._seq = (first_seq - 1) & MAX_SEQ
        self._decoder = Decoder()
        self._needs_identify = False

    @property
    def url(self) -> str:
        """The URL of the transport, for messages."""
        return self.transport.url

    def stats(self) -> Stats:
        """A snapshot of the counters, the decoder's included."""
        counts = dict(self.counts)
        counts["resyncs"] = self._decoder.resyncs
        counts["skipped_bytes"] = self._decoder.skipped_bytes
        return Stats(**counts)

    def close(self) -> None:
        """Close the transport."""
        self.transport.close()

    def next_seq(self) -> int:
        """The sequence number of the next request (it wraps at 65535)."""
        self._seq = (self._seq + 1) & MAX_SEQ
        return self._seq

    @overload
    def transact(
        self, ptype: PacketType, payload: bytes = b"", parse: None = None, *, wait_s: float = 0.0
    ) -> Packet: ...

    @overload
    def transact(self, ptype: PacketType, payload: bytes, parse: Reply[_R], *, wait_s: float = 0.0) -> _R: ...

    def transact(
        self, ptype: PacketType, payload: bytes = b"", parse: Reply[_R] | None = None, *, wait_s: float = 0.0
    ) -> _R | Packet:
        """Send one request and return its reply, retrying what the link damages.

        Parameters
        ----------
        ptype : PacketType
            The request's type.
        payload : bytes
            The request's payload.
        parse : reply class, optional
            Parses the reply's payload; without it the packet is returned.
        wait_s : float
            Added to the reply timeout (a long-polling STATUS).

        Raises
        ------
        BoardError
            For an ERROR reply (other than ``BAD_CRC``, which is retried).
        IncompatibleFirmware
            If the board speaks or demands another protocol version.
        BoardNotResponding, ProtocolError, TransportError
            If every attempt timed out, was damaged, or the link stayed down.
        """
        seq = self.next_seq()
        request = encode_packet(ptype, seq, payload)
        expected = reply_type(ptype)
        timeout_s = self.timeout_s + wait_s
        attempts = 0
        kind: Literal["timeout", "garbled", "link"]
        problem: Exception
        while True:
            attempts += 1
            try:
                self.transport.write(request)
                self.counts["bytes_sent"] += len(request)
                packet = self._receive(seq, expected, timeout_s)
                if packet.type == PacketType.ERROR:
                    self._raise_refusal(ptype, packet)
                result = parse.unpack(packet.payload) if parse is not None else packet
            except (errors.BoardError, errors.IncompatibleFirmware):
                raise
            except errors.TransportTimeout as exc:
                self.counts["timeouts"] += 1
                kind, problem = "timeout", exc
            except Garbled as exc:
                self.counts["crc_errors"] += 1
                kind, problem = "garbled", exc
            except errors.ProtocolError as exc:
                kind, problem = "garbled", exc
            except errors.TransportError as exc:
                kind, problem = "link", exc
                self._reopen(exc)
            else:
                if self._needs_identify and ptype != PacketType.IDENTIFY:
                    self._needs_identify = False
                    if self.link_recovery is not None:
                        self.link_recovery.verify()
                return result
            if attempts > self.retries:
                what = f"{self.url}: {ptype.name} (seq {seq}) failed {attempts} times; last: {problem}"
                if kind == "timeout":
                    raise errors.BoardNotResponding(f"{what} (the board does not answer)")
                if kind == "garbled":
                    raise errors.ProtocolError(f"{what} (every reply was damaged)")
                raise errors.TransportError(what)
            self.counts["retries"] += 1
            self.flush_input()

    def _reopen(self, cause: errors.TransportError) -> None:
        """The link failed: have it re-opened, then start the decoder afresh."""
        if self.link_recovery is None:
            raise cause
        self.link_recovery.reopen(cause)
        self._decoder.clear()
        self._needs_identify = True

    def _receive(self, seq: int, expected: int, timeout_s: float) -> Packet:
        """The reply to request ``seq``: late replies to earlier requests are dropped."""
        deadline = time.monotonic() + timeout_s
        decoder = self._decoder
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise errors.TransportTimeout(f"{self.url}: no reply within {timeout_s:.3g} s")
            data = self.transport.read_exact(decoder.bytes_needed(), remaining)
            self.counts["bytes_received"] += len(data)
            for item in decoder.feed(data):
                if isinstance(item, DamagedPacket):
                    if item.header.seq == seq:
                        raise Garbled(f"reply {item.header.seq} failed its CRC-32")
                    continue
                if item.seq != seq or item.type not in (expected, PacketType.ERROR):
                    self.counts["stale_replies"] += 1
                    continue
                if item.version != PROTOCOL_VERSION:
                    raise errors.IncompatibleFirmware(
                        f"{self.url}: the board speaks protocol version {item.version}; "
                        f"this driver speaks version {PROTOCOL_VERSION}"
                    )
                return item

    def _raise_refusal(self, ptype: PacketType, packet: Packet) -> None:
        """Turn an ERROR reply into the error it means."""
        refusal = ErrorReply.unpack(packet.payload)
        if refusal.code == ErrorCode.BAD_CRC:
            raise Garbled("the board received the request damaged")
        if refusal.code == ErrorCode.BAD_VERSION:
            raise errors.IncompatibleFirmware(
                f"{self.url}: the board refuses protocol version {PROTOCOL_VERSION}: "
                f"{printable(refusal.message) or 'BAD_VERSION'}"
            )
        raise errors.BoardError(
            f"{self.url}: the board refused {ptype.name}: {printable(refusal.describe())}", code=refusal.code
        )

    def flush_input(self) -> None:
        """Drop whatever has arrived and start the decoder afresh (before a retry)."""
        try:
            self.transport.discard_input()
        except errors.TransportError:
            pass
        self._decoder.clear()
