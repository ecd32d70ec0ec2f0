"""The loopback HTTP front of the viewer (``mpitof view``): the page, and the
daemon's API and event stream proxied to its Unix socket, or one recorded file.

Every request needs the token: ``?token=...`` in the URL (which sets an HttpOnly,
``SameSite=Strict`` cookie for the page's own requests), the cookie, or
``Authorization: Bearer <token>``.  None is answered 401, a wrong one 403.  A POST
must also carry the ``X-Mpitof-Viewer`` header (which a cross-site form cannot
send, and a cross-site script cannot without a CORS preflight that is never
granted) and, when the browser sends an ``Origin``, come from the page's own.
"""

from __future__ import annotations

import hmac
from pathlib import Path
from typing import Any

from mpitof.extras import needs

with needs("daemon", "mpitof view"):
    import httpx
    from starlette.applications import Starlette
    from starlette.requests import Request
    from starlette.responses import FileResponse, JSONResponse, Response, StreamingResponse
    from starlette.routing import Route

from mpitof.viewer import STATIC_FILES, static_path

#: Name of the cookie that carries the token.
COOKIE = "mpitof_viewer_token"
#: Header a POST must carry (CSRF: not sendable by a cross-site form).
CSRF_HEADER = "x-mpitof-viewer"
#: Headers of the daemon's answers passed on to the browser.
_PASSED = ("content-type", "location", "retry-after", "allow", "cache-control")


def _error(status: int, code: str, message: str) -> JSONResponse:
    return JSONResponse({"error": {"code": code, "message": message}}, status_code=status)


class TokenGuard:
    """ASGI layer: the token on every request, the CSRF rules on every POST.

    Parameters
    ----------
    app : ASGI application
    token : str
        The secret the printed URL carries.
    """

    def __init__(self, app: Any, token: str):
        self.app = app
        self.token = token

    def _given(self, request: Request) -> tuple[str | None, bool]:
        """The token the request carries, and whether it came in the URL."""
        if "token" in request.query_params:
            return request.query_params["token"], True
        auth = request.headers.get("authorization", "")
        if auth.lower().startswith("bearer "):
            return auth[7:].strip(), False
        return request.cookies.get(COOKIE), False

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        request = Request(scope)
        given, in_url = self._given(request)
        if not given:
            response: Response = _error(
                401, "unauthorized", "this viewer needs its token: open the URL mpitof view printed (?token=...)"
            )
        elif not hmac.compare_digest(given.encode(), self.token.encode()):
            response = _error(403, "forbidden", "wrong token: open the URL mpitof view printed (?token=...)")
        elif request.method not in ("GET", "HEAD") and not self._same_site(request):
            response = _error(
                403, "csrf", "a POST needs the X-Mpitof-Viewer header and the page's own Origin (use the page)"
            )
        else:
            if in_url:
                await self.app(scope, receive, _with_cookie(send, self.token))
            else:
                await self.app(scope, receive, send)
            return
        await response(scope, receive, send)

    @staticmethod
    def _same_site(request: Request) -> bool:
        if CSRF_HEADER not in request.headers:
            return False
        origin = request.headers.get("origin")
        if origin is None:
            return True
        host = request.headers.get("host", "")
        return origin in (f"http://{host}", f"https://{host}")


def _with_cookie(send: Any, token: str) -> Any:
    cookie = f"{COOKIE}={token}; HttpOnly; SameSite=Strict; Path=/".encode("latin-1")

    async def sending(message: dict[str, Any]) -> None:
        if message["type"] == "http.response.start":
            message = {**message, "headers": [*message.get("headers", []), (b"set-cookie", cookie)]}
        await send(message)

    return sending


async def _page(_request: Request) -> Response:
    return FileResponse(static_path("index.html"), headers={"Cache-Control": "no-store"})


async def _static(request: Request) -> Response:
    name = request.path_params["name"]
    if name not in STATIC_FILES:
        return _error(404, "not_found", f"no file {name}")
    return FileResponse(static_path(name), headers={"Cache-Control": "no-store"})


def _routes(mode: Any) -> list[Route]:
    return [
        Route("/", _page),
        Route("/static/{name}", _static),
        Route("/viewer/mode", mode),
    ]


def live_app(socket: Path, token: str) -> Any:
    """The front of the daemon listening on ``socket``: the page and its API, proxied.

    Parameters
    ----------
    socket : Path
        The daemon's Unix socket.
    token : str
        Needed on every request (:class:`TokenGuard`).
    """
    client = httpx.AsyncClient(
        transport=httpx.AsyncHTTPTransport(uds=str(socket)), base_url="http://localhost",
        timeout=httpx.Timeout(30.0, read=None),
    )

    async def mode(_request: Request) -> Response:
        return JSONResponse({"mode": "live", "daemon": str(socket)})

    async def proxy(request: Request) -> Response:
        path = request.url.path
        headers = {}
        if "content-type" in request.headers:
            headers["content-type"] = request.headers["content-type"]
        body = await request.body()
        upstream = client.build_request(
            request.method, path, params=request.url.query, content=body or None, headers=headers
        )
        try:
            answer = await client.send(upstream, stream=True)
        except httpx.TransportError as exc:
            return _error(502, "daemon_unreachable", f"the capture daemon at {socket} does not answer ({exc})")
        passed = {k: v for k, v in answer.headers.items() if k.lower() in _PASSED}
        if answer.headers.get("content-type", "").startswith("text/event-stream"):
            async def relay() -> Any:
                try:
                    async for chunk in answer.aiter_raw():
                        yield chunk
                except httpx.HTTPError:
                    return
                finally:
                    await answer.aclose()

            return StreamingResponse(relay(), status_code=answer.status_code, headers=passed)
        content = await answer.aread()
        await answer.aclose()
        return Response(content, status_code=answer.status_code, headers=passed)

    routes = _routes(mode) + [Route("/v1/{rest:path}", proxy, methods=["GET", "POST"])]
    return TokenGuard(Starlette(routes=routes), token)


def file_app(path: Path, token: str) -> Any:
    """The front of one recorded, solved sweep file: its maps and inspector, no daemon.

    Raises
    ------
    SolverError
        If the file has no decomposition (``mpitof solve`` it first).
    SettingError, StorageError
        If it cannot be read.
    """
    from starlette.concurrency import run_in_threadpool

    from mpitof.errors import MpitofError
    from mpitof.viewer.data import layers_payload, pixel_payload

    layers_payload(path)  # a file that cannot be shown is refused before the URL is printed

    async def mode(_request: Request) -> Response:
        return JSONResponse(
            {"mode": "file", "file": str(path), "layers_url": "/viewer/file/layers", "pixel_url": "/viewer/file/pixel"}
        )

    async def layers(_request: Request) -> Response:
        return JSONResponse(await run_in_threadpool(layers_payload, path))

    async def pixel(request: Request) -> Response:
        try:
            x, y = int(request.query_params["x"]), int(request.query_params["y"])
        except (KeyError, ValueError):
            return _error(422, "invalid_request", "give the pixel as ?x=COLUMN&y=ROW (integers)")
        try:
            return JSONResponse(await run_in_threadpool(pixel_payload, path, x, y))
        except MpitofError as exc:
            return _error(422, "invalid_request", str(exc))

    routes = _routes(mode) + [Route("/viewer/file/layers", layers), Route("/viewer/file/pixel", pixel)]
    return TokenGuard(Starlette(routes=routes), token)
