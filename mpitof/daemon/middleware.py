"""The two ASGI layers around the control API, and the JSON error bodies they answer with.

:class:`CatchAllMiddleware`, the outermost layer, turns any exception that escapes
a route into the documented 500 ``internal`` body and one JSON log line.
:class:`GuardMiddleware` runs before any routing or parsing: it checks who is
calling (``SO_PEERCRED`` on the Unix socket, the bearer token on TCP), that a body
is JSON, that it is no larger than ``[daemon] max_body_bytes``, and that it
arrives within ``[daemon] body_timeout_s``.  :func:`raw_error_response` is the same
JSON error as raw bytes, for the connection layer, outside any request.
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections.abc import Awaitable, Callable
from typing import Any

from mpitof.daemon.logs import log_event
from mpitof.daemon.security import Peer, PeerPolicy, token_matches

#: Key of the connection's peer in the ASGI scope's ``state`` (set by the protocol).
PEER_KEY = "mpitof_peer"
#: Key saying which listener a connection came through: ``unix`` or ``tcp``.
LISTENER_KEY = "mpitof_listener"


Scope = dict[str, Any]
Receive = Callable[[], Awaitable[dict[str, Any]]]
Send = Callable[[dict[str, Any]], Awaitable[None]]


def error_body(code: str, message: str, details: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """The JSON of an error response."""
    detail: dict[str, Any] = {"code": code, "message": message}
    if details is not None:
        detail["details"] = details
    return {"error": detail}


def raw_error_response(status: int, code: str, message: str) -> bytes:
    """A whole HTTP/1.1 error response with a JSON body and ``Connection: close``, as
    bytes, for the protocol layer (before or outside any request)."""
    import http

    body = json.dumps(error_body(code, message)).encode()
    reason = http.HTTPStatus(status).phrase
    head = (
        f"HTTP/1.1 {status} {reason}\r\ncontent-type: application/json\r\n"
        f"content-length: {len(body)}\r\nconnection: close\r\n\r\n"
    )
    return head.encode("latin-1") + body


async def _send_error(send: Send, status: int, code: str, message: str, headers: list | None = None) -> None:
    body = json.dumps(error_body(code, message)).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),
                *(headers or []),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


class GuardMiddleware:
    """Authentication and body limits, before the application sees a request.

    Parameters
    ----------
    app : ASGI application
    policy : PeerPolicy
        Who may use the Unix socket.
    max_body_bytes : int
        Largest body accepted; a larger ``Content-Length`` is refused at once, and a
        streamed body is counted and refused as soon as it passes the limit.
    token : str, optional
        Bearer token required on TCP connections.
    body_timeout_s : float
        Longest time for a whole body to arrive once the headers have; a slower
        one is answered 408 (``request_timeout``) and the connection closed.
    """

    def __init__(
        self,
        app: Any,
        *,
        policy: PeerPolicy,
        max_body_bytes: int,
        token: str | None = None,
        body_timeout_s: float = 10.0,
    ):
        self.app = app
        self.policy = policy
        self.max_body_bytes = int(max_body_bytes)
        self.token = token
        self.body_timeout_s = float(body_timeout_s)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        state = scope.get("state") or {}
        listener = state.get(LISTENER_KEY, "unix")
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        if listener == "tcp":
            if self.token is None or not token_matches(headers.get("authorization"), self.token):
                await _send_error(
                    send, 401, "unauthorized", "TCP clients must send 'Authorization: Bearer <token>'",
                    [(b"www-authenticate", b'Bearer realm="mpitof"')],
                )
                return
        else:
            peer: Peer | None = state.get(PEER_KEY)
            if peer is not None and not self.policy.allows(peer):
                await _send_error(
                    send, 403, "forbidden",
                    f"uid {peer.uid} may not use this daemon; allowed: {self.policy.describe()}",
                )
                return
        if scope["method"] in ("POST", "PUT", "PATCH"):
            length = headers.get("content-length")
            if length is not None:
                if not length.isdigit():
                    await _send_error(send, 400, "bad_request", "Content-Length is not a number")
                    return
                if int(length) > self.max_body_bytes:
                    await _send_error(
                        send, 413, "body_too_large",
                        f"request body of {int(length)} bytes exceeds the limit of {self.max_body_bytes} bytes",
                    )
                    return
            if int(length or 0) > 0 or "transfer-encoding" in headers:
                ctype = headers.get("content-type", "").split(";")[0].strip().lower()
                if ctype != "application/json":
                    await _send_error(
                        send, 415, "unsupported_media_type",
                        f"request bodies must be application/json, not {ctype or 'unspecified'!r}",
                    )
                    return
            body = await self._read_body(receive, send)
            if body is None:
                return
            receive = _replay(body, receive)
        await self.app(scope, receive, send)

    async def _read_body(self, receive: Receive, send: Send) -> bytes | None:
        chunks: list[bytes] = []
        size = 0
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.body_timeout_s
        while True:
            try:
                message = await asyncio.wait_for(receive(), max(0.0, deadline - loop.time()))
            except TimeoutError:
                await _send_error(
                    send, 408, "request_timeout",
                    f"the request body did not arrive within {self.body_timeout_s:g} s",
                )
                return None
            if message["type"] == "http.disconnect":
                return None
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_body_bytes:
                await _send_error(
                    send, 413, "body_too_large", f"request body exceeds the limit of {self.max_body_bytes} bytes"
                )
                return None
            chunks.append(chunk)
            if not message.get("more_body", False):
                return b"".join(chunks)


class CatchAllMiddleware:
    """The outermost layer: any exception that escapes the application becomes the
    documented JSON 500 (``internal``) and one JSON log line (``request_failed``,
    with the traceback), never a plain-text page or a raw traceback on stderr.

    A ``MemoryError``, an ``OverflowError``, a ``RecursionError``, a symlink loop's
    ``RuntimeError``: whatever it is, the daemon answers and goes on serving.
    """

    def __init__(self, app: Any):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def tracking_send(message: dict[str, Any]) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        except asyncio.CancelledError:
            raise
        except BaseException as exc:  # noqa: BLE001 - the one place every failure ends up
            if isinstance(exc, (KeyboardInterrupt, SystemExit)):
                raise
            log_event(
                "request_failed",
                level=logging.ERROR,
                method=scope.get("method"),
                path=scope.get("path"),
                error=f"{type(exc).__name__}: {exc}"[:500],
                exc_info=(type(exc), exc, exc.__traceback__),
            )
            if not started:
                try:
                    await _send_error(send, 500, "internal", internal_message(exc))
                except Exception:  # noqa: BLE001 - the client went away
                    pass


def internal_message(exc: BaseException) -> str:
    """The message of the 500 ``internal`` answer to ``exc``."""
    return (
        f"internal error ({type(exc).__name__}); the daemon goes on serving, and its log has the details "
        "(event request_failed)"
    )


def _replay(body: bytes, receive: Receive) -> Receive:
    sent = False

    async def replay() -> dict[str, Any]:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay
