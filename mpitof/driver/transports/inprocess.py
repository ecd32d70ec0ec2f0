"""In-process transport: a direct byte link to an emulated board in this process.

No port, no thread: :meth:`InProcessTransport.write` hands the bytes to the board,
:meth:`InProcessTransport.read_exact` pulls the board's replies.  The board's clock
decides how a wait passes: with a simulated clock a read that cannot be satisfied
raises :class:`~mpitof.errors.TransportTimeout` at once (the simulated time simply
runs out), with a real-time clock it sleeps in small steps up to the timeout.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol, runtime_checkable

from mpitof.driver.transports.base import Transport
from mpitof.errors import DeviceNotFound, TransportError, TransportTimeout

#: First and longest sleep between polls of a real-time board, seconds.
_POLL_MIN_S = 0.0002
_POLL_MAX_S = 0.005
#: Simulated time one failed reconnection attempt takes (a USB enumeration), seconds.
RECONNECT_PROBE_S = 0.25
#: Most bytes pulled from the board at once.
_PULL_BYTES = 1 << 20


class _Clock(Protocol):
    simulated: bool

    def now(self) -> float: ...

    def advance_to(self, t: float) -> None: ...


class BoardLike(Protocol):
    """What the transport talks to: a :class:`~mpitof.emulator.board.Board` or a wrapper."""

    def write(self, data: bytes, /) -> None: ...

    def read(self, max_bytes: int, /) -> bytes: ...

    def reset(self) -> None: ...


@runtime_checkable
class _Unpluggable(Protocol):
    """A board-like object that can take the link down (disconnect faults)."""

    on_disconnect: Callable[[float], None] | None


class _WallClock:
    """Stand-in when the board-like object has no ``clock``."""

    simulated = False

    def now(self) -> float:
        return time.monotonic()

    def advance_to(self, t: float) -> None:
        delay = t - time.monotonic()
        if delay > 0:
            time.sleep(delay)


class InProcessTransport(Transport):
    """A :class:`~mpitof.driver.transports.base.Transport` straight to a board object.

    Parameters
    ----------
    board : board-like
        An :class:`~mpitof.emulator.board.Board`, a
        :class:`~mpitof.emulator.faults.FaultyLink`, or anything with ``write(data)``,
        ``read(max_bytes) -> bytes`` and ``reset()``; its ``clock`` attribute, if
        any, times the waits.  If it has an ``on_disconnect`` attribute, the
        transport sets it: the link then goes down for the given time, as an
        unplugged USB cable does (writes and reads raise
        :class:`~mpitof.errors.TransportError`, :meth:`reconnect` raises
        :class:`~mpitof.errors.DeviceNotFound` until the time is up).
    url : str, optional
        The URL the board was named by, for messages and metadata.
    """

    def __init__(self, board: BoardLike, url: str = "emulator://") -> None:
        self.url = url
        self._board = board
        clock = getattr(board, "clock", None)
        self._clock: _Clock = clock if clock is not None else _WallClock()
        self._pending = bytearray()
        self._closed = False
        self._down_until: float | None = None
        #: Times the link went down (disconnect faults).
        self.disconnects = 0
        if isinstance(board, _Unpluggable):
            board.on_disconnect = self._unplug

    @property
    def board(self) -> BoardLike:
        """The board-like object this transport talks to."""
        return self._board

    # -- Transport -----------------------------------------------------------------

    def write(self, data: bytes) -> None:
        """Hand ``data`` to the board.

        Raises
        ------
        TransportError
            If the transport is closed or the link is down.
        """
        self._check_link()
        self._board.write(bytes(data))

    def read_exact(self, n: int, timeout_s: float) -> bytes:
        """Return exactly ``n`` bytes from the board.

        Raises
        ------
        TransportTimeout
            If the board has not produced ``n`` bytes when ``timeout_s`` (board
            clock) has passed; the bytes that did arrive are discarded.
        TransportError
            If the transport is closed or the link is down.
        ValueError
            If ``n`` or ``timeout_s`` is negative.
        """
        if n < 0:
            raise ValueError(f"cannot read {n} bytes")
        if not timeout_s >= 0:
            raise ValueError(f"timeout must be >= 0 s, got {timeout_s}")
        self._check_link()
        pending = self._pending
        clock = self._clock
        deadline = clock.now() + timeout_s
        poll_s = _POLL_MIN_S
        while len(pending) < n:
            chunk = self._board.read(max(n - len(pending), _PULL_BYTES))
            if chunk:
                pending += chunk
                poll_s = _POLL_MIN_S
                continue
            self._check_link()
            now = clock.now()
            if now >= deadline:
                got = len(pending)
                pending.clear()
                raise TransportTimeout(
                    f"{self.url}: {got} of {n} bytes arrived within {timeout_s:.3g} s"
                )
            if clock.simulated:
                clock.advance_to(deadline)
            else:
                time.sleep(min(poll_s, deadline - now))
                poll_s = min(2 * poll_s, _POLL_MAX_S)
        if len(pending) == n:
            out = bytes(pending)
            pending.clear()
        else:
            out = bytes(pending[:n])
            del pending[:n]
        return out

    def discard_input(self) -> int:
        """Drop the bytes received and not yet read, and those the board has queued."""
        dropped = len(self._pending)
        self._pending.clear()
        if self._closed or self._is_down():
            return dropped
        while chunk := self._board.read(_PULL_BYTES):
            dropped += len(chunk)
        return dropped

    def reconnect(self) -> None:
        """Bring the link back after a disconnect.

        With a simulated clock each failed attempt lets :data:`RECONNECT_PROBE_S` of
        simulated time pass, as a real enumeration attempt takes time.

        Raises
        ------
        DeviceNotFound
            If the link is still down.
        TransportError
            If the transport is closed.
        """
        if self._closed:
            raise TransportError(f"{self.url}: transport is closed")
        self._pending.clear()
        if self._down_until is None:
            return
        if self._is_down() and self._clock.simulated:
            self._clock.advance_to(self._clock.now() + RECONNECT_PROBE_S)
        if self._is_down():
            raise DeviceNotFound(f"{self.url}: device not present (disconnected)")
        self._down_until = None

    def close(self) -> None:
        """Detach from the board.  Idempotent."""
        self._closed = True
        self._pending.clear()

    # -- internals -----------------------------------------------------------------

    def _unplug(self, duration_s: float) -> None:
        self.disconnects += 1
        self._pending.clear()
        self._down_until = self._clock.now() + duration_s

    def _is_down(self) -> bool:
        return self._down_until is not None and self._clock.now() < self._down_until

    def _check_link(self) -> None:
        if self._closed:
            raise TransportError(f"{self.url}: transport is closed")
        if self._down_until is not None:
            # Once down, the link stays unusable until reconnect(), like a stale USB handle.
            raise TransportError(f"{self.url}: link is down (device disconnected)")

    def __repr__(self) -> str:
        return f"<InProcessTransport {self.url}>"
