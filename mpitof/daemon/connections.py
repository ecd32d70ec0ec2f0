"""The daemon's HTTP connections: who is calling, how many may be open, how long a
request's head may take, and what the event loop's own errors leave in the log.

Connections are bounded (:class:`PeerCredProtocol`): each listener has its own cap
(``[daemon] max_connections_unix`` and ``max_connections_tcp``, so a TCP flood
never takes the Unix socket's share), the caps are fitted under the process's
file-descriptor limit (:func:`fit_connection_caps`: ``RLIMIT_NOFILE``, raised to
its hard limit when needed), and a connection that has not sent a request's
headers within ``header_timeout_s`` is closed.  Errors of the event loop itself
(``accept()`` failing with ``EMFILE``) are JSON log lines (:class:`LoopErrors`),
at most one per kind every :data:`LOOP_ERROR_PERIOD_S`.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import resource
import socket
import time
from typing import Any

from mpitof.daemon.logs import log_event
from mpitof.daemon.middleware import LISTENER_KEY, PEER_KEY, raw_error_response
from mpitof.daemon.security import Peer, peer_credentials
from mpitof.daemon.sockets import ACCEPT_BATCH
from mpitof.extras import needs

with needs("daemon", "mpitof.daemon.connections"):
    from uvicorn.protocols.http.h11_impl import H11Protocol

#: A peer whose credentials could not be read: refused by every policy.
_UNKNOWN_PEER = Peer(pid=-1, uid=-1, gid=-1, groups=frozenset())
#: File descriptors kept free of connections for the daemon's own files, pipes, the
#: device and the journal, and for one accept burst on each listener.
FD_RESERVE = 128 + 2 * ACCEPT_BATCH
#: Shortest time between two log lines for the same kind of event-loop error, seconds.
LOOP_ERROR_PERIOD_S = 10.0


class ConnectionLimits:
    """Open connections per listener, against their caps (shared by every connection).

    Parameters
    ----------
    caps : dict
        ``{"unix": n, "tcp": m}``: most connections open at once on each listener.
    header_timeout_s : float
        Longest wait for a request's headers, from the connection (or the end of the
        previous answer).
    """

    def __init__(self, caps: dict[str, int], header_timeout_s: float):
        self.caps = dict(caps)
        self.header_timeout_s = float(header_timeout_s)
        self.open = dict.fromkeys(self.caps, 0)
        self.refused = dict.fromkeys(self.caps, 0)
        self.timed_out = 0
        self._last_refusal_log = 0.0

    def admit(self, listener: str) -> bool:
        """Count a new connection in, or say it is over the cap (then it is not counted)."""
        if self.open[listener] >= self.caps[listener]:
            self.refused[listener] += 1
            now = time.monotonic()
            if now - self._last_refusal_log >= LOOP_ERROR_PERIOD_S:
                self._last_refusal_log = now
                log_event(
                    "connections_refused", level=30, listener=listener, cap=self.caps[listener],
                    refused_total=self.refused[listener],
                )
            return False
        self.open[listener] += 1
        return True

    def leave(self, listener: str) -> None:
        self.open[listener] -= 1


class PeerCredProtocol(H11Protocol):
    """uvicorn's h11 protocol, plus who is on the other end of each connection, and
    the daemon's connection limits.

    The peer (``SO_PEERCRED``, ``SO_PEERGROUPS``) and the listener kind are put into
    the connection's copy of the ASGI ``state``, where
    :class:`~mpitof.daemon.middleware.GuardMiddleware` reads them for every request.  A
    connection over its listener's cap gets a JSON 503 (``busy``) and is closed at
    once; one that sends no complete request head within the header timeout is
    closed (with a JSON 408 if it had sent part of one).
    """

    limits: ConnectionLimits | None = None
    """Set on the class by :func:`run_daemon` (uvicorn builds the protocol itself)."""

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        sock = transport.get_extra_info("socket")
        self._listener = "unix" if sock is not None and sock.family == socket.AF_UNIX else "tcp"
        self._admitted = False
        self._header_timer: asyncio.TimerHandle | None = None
        self._received = False
        self._seen_cycle: Any = None
        limits = self.limits
        if limits is not None and not limits.admit(self._listener):
            transport.write(
                raw_error_response(
                    503, "busy", f"too many connections on the {self._listener} listener "
                    f"(at most {limits.caps[self._listener]}); retry later",
                )
            )
            transport.close()
            self.transport = transport
            return
        self._admitted = True
        super().connection_made(transport)
        state = dict(self.app_state)
        state[LISTENER_KEY] = self._listener
        if self._listener == "unix":
            try:
                state[PEER_KEY] = peer_credentials(sock)
            except OSError:
                state[PEER_KEY] = _UNKNOWN_PEER
        self.app_state = state
        self._arm_header_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        if not self._admitted:
            return
        self._admitted = False
        self._cancel_header_timer()
        if self.limits is not None:
            self.limits.leave(self._listener)
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        if not self._admitted:
            return
        self._received = True
        super().data_received(data)

    def handle_events(self) -> None:
        super().handle_events()
        if self.cycle is not None and self.cycle is not self._seen_cycle:
            self._seen_cycle = self.cycle  # a request head is complete: the body has its own timeout
            self._cancel_header_timer()

    def on_response_complete(self) -> None:
        # Armed before uvicorn handles a pipelined request (which cancels it again).
        self._received = False
        self._arm_header_timer()
        super().on_response_complete()

    def send_400_response(self, msg: str) -> None:
        """A request that is not HTTP: the documented JSON 400 (``bad_request``), not text."""
        self._cancel_header_timer()
        if not self.transport.is_closing():
            self.transport.write(raw_error_response(400, "bad_request", f"not a valid HTTP/1.1 request: {msg}"))
        self.transport.close()

    def _arm_header_timer(self) -> None:
        self._cancel_header_timer()
        if self.limits is not None and not self.transport.is_closing():
            self._header_timer = self.loop.call_later(self.limits.header_timeout_s, self._header_timeout)

    def _cancel_header_timer(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _header_timeout(self) -> None:
        self._header_timer = None
        if self.transport.is_closing():
            return
        if self.cycle is not None and not self.cycle.response_complete:
            return  # a request is being answered
        assert self.limits is not None
        self.limits.timed_out += 1
        if self._received:
            self.transport.write(
                raw_error_response(
                    408, "request_timeout",
                    f"the request headers did not arrive within {self.limits.header_timeout_s:g} s",
                )
            )
        self.transport.close()


def fit_connection_caps(unix: int, tcp: int | None) -> dict[str, int]:
    """The connection caps, fitted under the file-descriptor limit.

    The soft ``RLIMIT_NOFILE`` is raised (up to the hard limit) until the caps plus
    :data:`FD_RESERVE` fit; if they still do not, both caps shrink in proportion,
    and a ``connection_caps_reduced`` warning says so.  ``tcp`` is None without a
    TCP listener.
    """
    wanted = unix + (tcp or 0) + FD_RESERVE
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and soft < wanted:
        target = wanted if hard == resource.RLIM_INFINITY else min(wanted, hard)
        with contextlib.suppress(ValueError, OSError):
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
    caps = {"unix": unix, "tcp": tcp or 0}
    if soft != resource.RLIM_INFINITY and soft < wanted:
        room = max(2, soft - FD_RESERVE)
        scale = room / (unix + (tcp or 0))
        caps = {"unix": max(1, int(unix * scale)), "tcp": max(1, int((tcp or 0) * scale)) if tcp else 0}
        log_event(
            "connection_caps_reduced", level=30, nofile=soft, wanted=wanted,
            max_connections_unix=caps["unix"], max_connections_tcp=caps["tcp"],
            hint="raise LimitNOFILE (systemd) or ulimit -n",
        )
    return caps


class LoopErrors:
    """The event loop's exception handler: every error a JSON line, at most one per
    kind (its message) every ``period_s``, with the count of those left out.

    ``accept()`` failing for want of file descriptors repeats every second per
    listener while it lasts; asyncio's own handler would print a traceback each time.
    """

    def __init__(self, period_s: float = LOOP_ERROR_PERIOD_S):
        self.period_s = period_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def __call__(self, _loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
        message = str(context.get("message") or "event loop error")
        exc = context.get("exception")
        now = time.monotonic()
        if now - self._last.get(message, -1e9) < self.period_s:
            self._suppressed[message] = self._suppressed.get(message, 0) + 1
            return
        self._last[message] = now
        fields: dict[str, Any] = {"message": message, "suppressed": self._suppressed.pop(message, 0)}
        if exc is not None:
            fields["error"] = f"{type(exc).__name__}: {exc}"
            if isinstance(exc, OSError) and exc.errno is not None:
                fields["errno"] = errno.errorcode.get(exc.errno, exc.errno)
        log_event("event_loop_error", level=logging.ERROR, **fields)
