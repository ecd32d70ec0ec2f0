"""The control API: a FastAPI application over the :class:`CaptureService`.

Routes (``docs/daemon.md`` has examples with ``curl --unix-socket``)::

    GET  /v1/ping                  who answers: version, pid, device, data root
    GET  /v1/status                daemon, device, queue, solver, driver counters
    POST /v1/sweeps                submit a sweep plan            -> 202, SweepInfo
    GET  /v1/sweeps                list plans (?limit=&state=)
    GET  /v1/sweeps/{id}           one plan with the progress of its sweeps
    POST /v1/sweeps/{id}/cancel    cancel it
    POST /v1/queue/pause           start no new sweep
    POST /v1/queue/resume          start sweeps again
    GET  /metrics                  Prometheus text
    GET  /openapi.json             the OpenAPI document

Every error is ``{"error": {"code": ..., "message": ...}}`` with a fitting HTTP
status.  :class:`GuardMiddleware` runs before any routing or parsing: it checks
who is calling (``SO_PEERCRED`` on the Unix socket, the bearer token on TCP), that
a body is JSON, and that it is no larger than ``[daemon] max_body_bytes``.
"""

from __future__ import annotations

import json
from collections.abc import Awaitable, Callable
from typing import Any

from fastapi import FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from mpitof import __version__
from mpitof.daemon import API_PREFIX, metrics
from mpitof.daemon.models import (
    DaemonStatus,
    ErrorBody,
    Ping,
    QueueStatus,
    SweepInfo,
    SweepList,
    SweepRequest,
)
from mpitof.daemon.security import Peer, PeerPolicy, token_matches
from mpitof.daemon.service import CaptureService
from mpitof.errors import DaemonError

#: Key of the connection's peer in the ASGI scope's ``state`` (set by the protocol).
PEER_KEY = "mpitof_peer"
#: Key saying which listener a connection came through: ``unix`` or ``tcp``.
LISTENER_KEY = "mpitof_listener"

_ERRORS = {
    400: {"model": ErrorBody, "description": "malformed JSON or a plan the board cannot run"},
    403: {"model": ErrorBody, "description": "output path outside the data root, or caller not allowed"},
    404: {"model": ErrorBody, "description": "no such sweep (or forgotten after [daemon] history_size)"},
    409: {"model": ErrorBody, "description": "the file exists, or the sweep has already ended"},
    413: {"model": ErrorBody, "description": "request body larger than [daemon] max_body_bytes"},
    422: {"model": ErrorBody, "description": "request body that does not fit the model"},
    429: {"model": ErrorBody, "description": "queue full: retry after a sweep finishes"},
    503: {"model": ErrorBody, "description": "the daemon is stopping"},
}

Scope = dict[str, Any]
Receive = Callable[[], Awaitable[dict[str, Any]]]
Send = Callable[[dict[str, Any]], Awaitable[None]]


def error_body(code: str, message: str, details: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """The JSON of an error response."""
    detail: dict[str, Any] = {"code": code, "message": message}
    if details is not None:
        detail["details"] = details
    return {"error": detail}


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
    """

    def __init__(self, app: Any, *, policy: PeerPolicy, max_body_bytes: int, token: str | None = None):
        self.app = app
        self.policy = policy
        self.max_body_bytes = int(max_body_bytes)
        self.token = token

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
        while True:
            message = await receive()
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


def _replay(body: bytes, receive: Receive) -> Receive:
    sent = False

    async def replay() -> dict[str, Any]:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay


def _validation_response(exc: RequestValidationError) -> JSONResponse:
    errors = list(exc.errors())
    for err in errors:
        if err.get("type") == "json_invalid":
            why = (err.get("ctx") or {}).get("error", "JSON decode error")
            return JSONResponse(
                error_body("malformed_json", f"the request body is not valid JSON: {why}"), status_code=400
            )
    problems = []
    details = []
    for err in errors[:20]:
        loc = [str(p) for p in err.get("loc", ()) if p != "body"]
        field = ".".join(loc) or "(body)"
        msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
        problems.append(f"{field}: {msg}")
        details.append({"field": field, "problem": msg, "type": err.get("type")})
    return JSONResponse(error_body("invalid_request", "; ".join(problems[:5]), details), status_code=422)


def create_app(
    service: CaptureService,
    *,
    policy: PeerPolicy,
    max_body_bytes: int,
    token: str | None = None,
) -> Any:
    """Build the ASGI application: the FastAPI routes inside :class:`GuardMiddleware`."""
    app = FastAPI(
        title="mpitof capture daemon",
        version=__version__,
        description="Queue sweeps of the multi-frequency ToF camera and follow their capture and "
        "decomposition. Served on a Unix socket (`curl --unix-socket /run/mpitof/mpitof.sock "
        "http://localhost/v1/status`); TCP, when enabled, needs `Authorization: Bearer <token>`.",
        docs_url=None,
        redoc_url=None,
    )

    @app.exception_handler(DaemonError)
    async def _daemon_error(_request: Request, exc: DaemonError) -> JSONResponse:
        headers = {"Retry-After": "1"} if exc.code == "queue_full" else None
        return JSONResponse(
            error_body(exc.code or "error", str(exc)), status_code=exc.status_code or 500, headers=headers
        )

    @app.exception_handler(RequestValidationError)
    async def _invalid(_request: Request, exc: RequestValidationError) -> JSONResponse:
        return _validation_response(exc)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "error")
        return JSONResponse(error_body(code, str(exc.detail)), status_code=exc.status_code)

    @app.get(f"{API_PREFIX}/ping", response_model=Ping, tags=["daemon"])
    async def ping() -> Ping:
        """Who answers on this socket."""
        return service.ping()

    @app.get(f"{API_PREFIX}/status", response_model=DaemonStatus, tags=["daemon"])
    async def status() -> DaemonStatus:
        """Daemon, device, queue and solver status, with the driver's counters."""
        return service.status()

    @app.post(
        f"{API_PREFIX}/sweeps",
        response_model=SweepInfo,
        status_code=202,
        responses=_ERRORS,
        tags=["sweeps"],
    )
    def submit(plan: SweepRequest) -> JSONResponse:
        """Queue a sweep plan; answers 202 with the plan and its id, or 429 when the queue is full."""
        info = service.submit(plan)
        return JSONResponse(
            info.model_dump(mode="json"),
            status_code=202,
            headers={"Location": f"{API_PREFIX}/sweeps/{info.id}"},
        )

    @app.get(f"{API_PREFIX}/sweeps", response_model=SweepList, tags=["sweeps"])
    async def list_sweeps(
        limit: int = Query(100, ge=0, le=10_000, description="most recent plans to list"),
        state: str | None = Query(None, max_length=20, description="only plans in this state"),
    ) -> SweepList:
        """The most recent plans, oldest first."""
        return service.list_sweeps(limit=limit, state=state)

    @app.get(f"{API_PREFIX}/sweeps/{{sweep_id}}", response_model=SweepInfo, responses={404: _ERRORS[404]}, tags=["sweeps"])
    async def get_sweep(sweep_id: int) -> SweepInfo:
        """One plan with the progress of each of its sweeps."""
        return service.get_sweep(sweep_id)

    @app.post(f"{API_PREFIX}/sweeps/{{sweep_id}}/cancel", response_model=SweepInfo, responses=_ERRORS, tags=["sweeps"])
    def cancel(sweep_id: int) -> SweepInfo:
        """Cancel a plan: it leaves the queue, or its sweep stops after the frame in flight."""
        return service.cancel(sweep_id)

    @app.post(f"{API_PREFIX}/queue/pause", response_model=QueueStatus, tags=["queue"])
    def pause() -> QueueStatus:
        """Start no new sweep (the running one finishes)."""
        return service.pause()

    @app.post(f"{API_PREFIX}/queue/resume", response_model=QueueStatus, tags=["queue"])
    def resume() -> QueueStatus:
        """Start sweeps again, also after a storage error paused the queue."""
        return service.resume()

    @app.get("/metrics", response_class=PlainTextResponse, tags=["daemon"])
    async def metrics_text() -> PlainTextResponse:
        """Prometheus text format: frames, sweeps, retries, CRC errors, reconnects,
        queue depth, solver time."""
        return PlainTextResponse(service.metrics_text(), media_type=metrics.CONTENT_TYPE)

    return GuardMiddleware(app, policy=policy, max_body_bytes=max_body_bytes, token=token)

