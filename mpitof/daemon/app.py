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
    GET  /metrics                  Prometheus text (OpenMetrics on request)
    GET  /openapi.json             the OpenAPI document

Every error is ``{"error": {"code": ..., "message": ...}}`` with a fitting HTTP
status, whatever went wrong: :class:`CatchAllMiddleware`, the outermost layer,
turns any exception that escapes a route into the documented 500 ``internal``
body and one JSON log line.  :class:`GuardMiddleware` runs before any routing or
parsing: it checks who is calling (``SO_PEERCRED`` on the Unix socket, the bearer
token on TCP), that a body is JSON, that it is no larger than ``[daemon]
max_body_bytes``, and that it arrives within ``[daemon] body_timeout_s``.
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections.abc import Awaitable, Callable
from typing import Any

from fastapi import FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from mpitof import __version__
from mpitof.daemon import API_PREFIX, metrics
from mpitof.daemon.logs import log_event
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

#: Every error the API answers with: status -> (codes, when).  The OpenAPI document
#: declares them (with :class:`ErrorBody`), and ``docs/daemon.md`` repeats them.
ERRORS: dict[int, str] = {
    400: "`malformed_json`: the body is not JSON (or not UTF-8); `bad_request`: not HTTP, or a bad "
    "Content-Length; `invalid_plan`: a plan the board or the solver cannot run",
    401: "`unauthorized`: a TCP request without the right bearer token",
    403: "`path_refused`: an output path outside the data root or in the state directory; "
    "`forbidden`: a caller outside the allowed group",
    404: "`not_found`: no such sweep (or forgotten after [daemon] history_size), or no such route",
    405: "`method_not_allowed`: the route exists with other methods (see the Allow header)",
    408: "`request_timeout`: the request's headers or body did not arrive in time",
    409: "`exists`: the file exists or a queued plan claims it; `conflict`: the sweep has already ended",
    413: "`body_too_large`: a body larger than [daemon] max_body_bytes",
    415: "`unsupported_media_type`: a body that is not application/json",
    422: "`invalid_request`: a body or parameter that does not fit the model (strict types)",
    429: "`queue_full`: [daemon] queue_size plans are waiting; retry after a sweep finishes",
    500: "`internal`: an unexpected error in the daemon (its log has a request_failed line)",
    503: "`busy`: too many connections on this listener; `stopping`: the daemon is shutting down",
    507: "`storage`: the journal cannot be written, so nothing was accepted (or the change is not durable)",
}
#: Errors any route may answer with (from the guard, the catch-all, the connection limits).
_COMMON = (401, 403, 408, 500, 503)


def _responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    codes = sorted({*_COMMON, *statuses})
    return {code: {"model": ErrorBody, "description": ERRORS[code]} for code in codes}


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
                    await _send_error(send, 500, "internal", _internal_message(exc))
                except Exception:  # noqa: BLE001 - the client went away
                    pass


def _internal_message(exc: BaseException) -> str:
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


#: Codes of the HTTP errors Starlette raises itself.
_HTTP_CODES = {400: "malformed_json", 404: "not_found", 405: "method_not_allowed"}


def create_app(
    service: CaptureService,
    *,
    policy: PeerPolicy,
    max_body_bytes: int,
    token: str | None = None,
    body_timeout_s: float = 10.0,
) -> Any:
    """Build the ASGI application: the FastAPI routes inside :class:`GuardMiddleware`,
    inside :class:`CatchAllMiddleware`."""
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
            error_body(exc.code or "internal", str(exc)), status_code=exc.status_code or 500, headers=headers
        )

    @app.exception_handler(RequestValidationError)
    async def _invalid(_request: Request, exc: RequestValidationError) -> JSONResponse:
        return _validation_response(exc)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = _HTTP_CODES.get(exc.status_code, "bad_request" if exc.status_code < 500 else "internal")
        message = str(exc.detail)
        headers = dict(exc.headers or {})
        if exc.status_code == 400:  # FastAPI's "There was an error parsing the body"
            message = "the request body is not valid JSON (or not UTF-8): " + message[:1].lower() + message[1:]
        if exc.status_code == 405:  # Starlette names the first matching route's methods only
            allowed = _allowed_methods(app, request.url.path)
            headers["Allow"] = ", ".join(allowed)
            message = f"{request.method} is not allowed on {request.url.path}; use {', '.join(allowed)}"
        return JSONResponse(error_body(code, message), status_code=exc.status_code, headers=headers or None)

    @app.exception_handler(Exception)
    async def _internal(_request: Request, exc: Exception) -> JSONResponse:
        # Starlette answers with this, then re-raises: CatchAllMiddleware logs it once.
        return JSONResponse(error_body("internal", _internal_message(exc)), status_code=500)

    @app.get(f"{API_PREFIX}/ping", response_model=Ping, responses=_responses(), tags=["daemon"])
    async def ping() -> Ping:
        """Who answers on this socket."""
        return service.ping()

    @app.get(f"{API_PREFIX}/status", response_model=DaemonStatus, responses=_responses(), tags=["daemon"])
    async def status() -> DaemonStatus:
        """Daemon, device, queue and solver status, with the driver's counters."""
        return service.status()

    @app.post(
        f"{API_PREFIX}/sweeps",
        response_model=SweepInfo,
        status_code=202,
        responses=_responses(400, 403, 409, 413, 415, 422, 429, 507),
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

    @app.get(f"{API_PREFIX}/sweeps", response_model=SweepList, responses=_responses(422), tags=["sweeps"])
    async def list_sweeps(
        limit: int = Query(100, ge=0, le=10_000, description="most recent plans to list"),
        state: str | None = Query(None, max_length=20, description="only plans in this state"),
    ) -> SweepList:
        """The most recent plans, oldest first."""
        return service.list_sweeps(limit=limit, state=state)

    @app.get(f"{API_PREFIX}/sweeps/{{sweep_id}}", response_model=SweepInfo, responses=_responses(404, 422), tags=["sweeps"])
    async def get_sweep(sweep_id: int) -> SweepInfo:
        """One plan with the progress of each of its sweeps."""
        return service.get_sweep(sweep_id)

    @app.post(
        f"{API_PREFIX}/sweeps/{{sweep_id}}/cancel",
        response_model=SweepInfo,
        responses=_responses(404, 409, 413, 415, 422, 507),
        tags=["sweeps"],
    )
    def cancel(sweep_id: int) -> SweepInfo:
        """Cancel a plan: it leaves the queue, or its sweep stops after the frame in flight."""
        return service.cancel(sweep_id)

    @app.post(f"{API_PREFIX}/queue/pause", response_model=QueueStatus, responses=_responses(413, 415, 507), tags=["queue"])
    def pause() -> QueueStatus:
        """Start no new sweep (the running one finishes)."""
        return service.pause()

    @app.post(f"{API_PREFIX}/queue/resume", response_model=QueueStatus, responses=_responses(413, 415, 507), tags=["queue"])
    def resume() -> QueueStatus:
        """Start sweeps again, also after a storage error paused the queue."""
        return service.resume()

    @app.get(
        "/metrics",
        response_class=PlainTextResponse,
        responses={**_responses(), 200: {"content": {"application/openmetrics-text": {}}}},
        tags=["daemon"],
    )
    async def metrics_text(request: Request) -> Response:
        """Prometheus text format, or OpenMetrics when ``Accept`` names
        ``application/openmetrics-text``: frames, sweeps, retries, CRC errors,
        reconnects, queue depth, the solve-time histogram, the process's CPU and memory."""
        accept = request.headers.get("accept")
        return Response(
            service.metrics_text(accept=accept), media_type=metrics.content_type(accept), headers={"Vary": "Accept"}
        )

    _document_security(app)
    guard = GuardMiddleware(
        app, policy=policy, max_body_bytes=max_body_bytes, token=token, body_timeout_s=body_timeout_s
    )
    return CatchAllMiddleware(guard)


def _allowed_methods(app: FastAPI, path: str) -> list[str]:
    """Every method some route of ``path`` answers."""
    methods: set[str] = set()
    for route in app.routes:
        regex = getattr(route, "path_regex", None)
        if regex is not None and regex.match(path) and getattr(route, "methods", None):
            methods.update(route.methods)
    return sorted(methods)


def _document_security(app: FastAPI) -> None:
    """Declare the bearer scheme in the OpenAPI document: TCP requests need it, the
    Unix socket checks the caller's credentials instead (hence the empty alternative)."""
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = generate()
            schema.setdefault("components", {})["securitySchemes"] = {
                "bearer": {
                    "type": "http",
                    "scheme": "bearer",
                    "description": "TCP only ([daemon] tcp_token_file); on the Unix socket the caller's "
                    "SO_PEERCRED credentials are checked instead.",
                }
            }
            schema["security"] = [{"bearer": []}, {}]
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]

