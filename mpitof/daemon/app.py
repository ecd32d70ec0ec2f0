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
    GET  /v1/events                the event stream (text/event-stream, docs/viewer.md)
    GET  /v1/sweeps/{id}/runs/{n}/layers   a decomposed run's layer maps (the viewer's)
    GET  /v1/sweeps/{id}/runs/{n}/pixel    one pixel's phasors and fitted paths (?x=&y=)
    GET  /metrics                  Prometheus text (OpenMetrics on request)
    GET  /openapi.json             the OpenAPI document

Every error is ``{"error": {"code": ..., "message": ...}}`` with a fitting HTTP
status, whatever went wrong (:data:`ERRORS` lists them).  The routes run inside the
two layers of :mod:`~mpitof.daemon.middleware`: the guard (who is calling, body
type, size and time) and the catch-all (any exception becomes the JSON 500).
"""

from __future__ import annotations

from typing import Any

from mpitof.extras import needs

with needs("daemon", "mpitof.daemon.app"):
    from fastapi import FastAPI, Query, Request
    from fastapi.exceptions import RequestValidationError
    from fastapi.responses import JSONResponse, PlainTextResponse, Response, StreamingResponse
    from starlette.exceptions import HTTPException as StarletteHTTPException

from mpitof import __version__
from mpitof.daemon import API_PREFIX, metrics
from mpitof.daemon.middleware import CatchAllMiddleware, GuardMiddleware, error_body, internal_message
from mpitof.daemon.models import (
    DaemonStatus,
    ErrorBody,
    Ping,
    QueueStatus,
    SweepInfo,
    SweepList,
    SweepRequest,
)
from mpitof.daemon.security import PeerPolicy
from mpitof.daemon.service import CaptureService
from mpitof.errors import DaemonError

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
        return JSONResponse(error_body("internal", internal_message(exc)), status_code=500)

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

    @app.get(f"{API_PREFIX}/events", responses=_responses(), tags=["viewer"])
    async def events(request: Request) -> StreamingResponse:
        """Server-sent events: sweep state changes, each frame's amplitude and phase
        (8-bit, base64), each completed decomposition (docs/viewer.md)."""
        stream = service.events.stream(stopping=lambda: service.stopping, disconnected=request.is_disconnected)
        return StreamingResponse(
            stream, media_type="text/event-stream",
            headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"},
        )

    @app.get(f"{API_PREFIX}/sweeps/{{sweep_id}}/runs/{{run}}/layers", responses=_responses(404, 409, 422), tags=["viewer"])
    def layers(sweep_id: int, run: int) -> JSONResponse:
        """A decomposed run's layer maps, path-count map and Fig. 4 histogram (docs/viewer.md)."""
        from mpitof.viewer.data import layers_payload

        return JSONResponse(_viewer_answer(layers_payload, service.solved_path(sweep_id, run)))

    @app.get(f"{API_PREFIX}/sweeps/{{sweep_id}}/runs/{{run}}/pixel", responses=_responses(404, 409, 422), tags=["viewer"])
    def pixel(
        sweep_id: int, run: int, x: int = Query(..., ge=0, le=10_000), y: int = Query(..., ge=0, le=10_000)
    ) -> JSONResponse:
        """One pixel's |z(f)| and arg z(f) with the fitted paths' model (docs/viewer.md)."""
        from mpitof.viewer.data import pixel_payload

        return JSONResponse(_viewer_answer(pixel_payload, service.solved_path(sweep_id, run), x, y))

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


def _viewer_answer(build: Any, *args: Any) -> Any:
    """``build(*args)``, a refusal of the file or pixel turned into the API's 422."""
    from mpitof.errors import MpitofError

    try:
        return build(*args)
    except MpitofError as exc:
        raise DaemonError(str(exc), status_code=422, code="invalid_request") from None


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

