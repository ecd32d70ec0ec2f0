"""A client of the daemon's API over its Unix socket (httpx), and how to find a daemon.

    with DaemonClient(Path("/run/mpitof/mpitof.sock")) as daemon:
        sweep = daemon.submit({"frequencies": "1:20", "integration_time_us": 10_000})
        print(daemon.sweep(sweep["id"])["state"])

Every refusal of the daemon becomes a :class:`~mpitof.errors.DaemonRefused` carrying
the HTTP status and the error code of the JSON answer; a daemon that cannot be
reached is a plain :class:`~mpitof.errors.DaemonError`.
"""

from __future__ import annotations

import errno
import socket
from pathlib import Path
from typing import Any

from mpitof.config import Config
from mpitof.daemon import API_PREFIX, SOCKET_NAME
from mpitof.errors import DaemonError, DaemonRefused
from mpitof.extras import needs

with needs("daemon", "mpitof.daemon.client"):
    import httpx


def socket_path(config: Config) -> Path:
    """The control socket of the daemon that ``config`` describes."""
    return Path(config.daemon.socket_directory).expanduser().absolute() / SOCKET_NAME


class DaemonClient:
    """HTTP+JSON over the daemon's Unix socket.

    Parameters
    ----------
    path : Path
        The control socket.
    timeout_s : float
        Per-request timeout, seconds.
    """

    def __init__(self, path: Path, *, timeout_s: float = 10.0):
        self.path = Path(path)
        self._http = httpx.Client(
            transport=httpx.HTTPTransport(uds=str(self.path)),
            base_url="http://localhost",
            timeout=timeout_s,
        )

    def close(self) -> None:
        """Close the connection pool.  Idempotent."""
        self._http.close()

    def __enter__(self) -> DaemonClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def request(self, method: str, url: str, *, json: Any = None, params: dict[str, Any] | None = None) -> Any:
        """Send one request; return the decoded JSON (or the text of a non-JSON answer).

        Raises
        ------
        DaemonError
            If the daemon cannot be reached (``status_code`` None).
        DaemonRefused
            If it refuses (``status_code`` and ``code`` from its answer).
        """
        try:
            response = self._http.request(method, url, json=json, params=params)
        except httpx.TransportError as exc:
            raise DaemonError(f"cannot reach the daemon at {self.path}: {_reason(exc)}") from None
        if response.status_code >= 400:
            code, message = "unknown", response.text.strip()[:300]
            try:
                body = response.json()["error"]
                code, message = str(body["code"]), str(body["message"])
            except (ValueError, KeyError, TypeError):
                pass
            raise DaemonRefused(
                f"the daemon refused ({response.status_code} {code}): {message}",
                status_code=response.status_code,
                code=code,
            )
        if response.headers.get("content-type", "").startswith("application/json"):
            return response.json()
        return response.text

    def ping(self) -> dict[str, Any]:
        """``GET /v1/ping``."""
        return self.request("GET", f"{API_PREFIX}/ping")

    def status(self) -> dict[str, Any]:
        """``GET /v1/status``."""
        return self.request("GET", f"{API_PREFIX}/status")

    def submit(self, plan: dict[str, Any]) -> dict[str, Any]:
        """``POST /v1/sweeps``: queue a plan (see :class:`~mpitof.daemon.models.SweepRequest`)."""
        return self.request("POST", f"{API_PREFIX}/sweeps", json=plan)

    def sweeps(self, *, limit: int = 100, state: str | None = None) -> dict[str, Any]:
        """``GET /v1/sweeps``."""
        params: dict[str, Any] = {"limit": limit}
        if state:
            params["state"] = state
        return self.request("GET", f"{API_PREFIX}/sweeps", params=params)

    def sweep(self, sweep_id: int) -> dict[str, Any]:
        """``GET /v1/sweeps/{id}``."""
        return self.request("GET", f"{API_PREFIX}/sweeps/{int(sweep_id)}")

    def cancel(self, sweep_id: int) -> dict[str, Any]:
        """``POST /v1/sweeps/{id}/cancel``."""
        return self.request("POST", f"{API_PREFIX}/sweeps/{int(sweep_id)}/cancel")

    def pause(self) -> dict[str, Any]:
        """``POST /v1/queue/pause``."""
        return self.request("POST", f"{API_PREFIX}/queue/pause")

    def resume(self) -> dict[str, Any]:
        """``POST /v1/queue/resume``."""
        return self.request("POST", f"{API_PREFIX}/queue/resume")

    def metrics(self) -> str:
        """``GET /metrics`` (Prometheus text)."""
        return str(self.request("GET", "/metrics"))


def _reason(exc: BaseException) -> str:
    cause = exc
    while cause.__cause__ is not None or cause.__context__ is not None:
        cause = cause.__cause__ or cause.__context__  # type: ignore[assignment]
    if isinstance(cause, OSError) and cause.strerror:
        return cause.strerror
    return str(exc) or type(exc).__name__


def probe_socket(path: Path) -> str:
    """Whether something accepts on the Unix socket ``path``: ``"accepting"``,
    ``"refused"`` (a stale socket, or none), or ``"denied"`` (no permission).

    A plain connect, closed at once; httpcore leaks the socket of a refused
    connection, so clients look before they ask.
    """
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(2.0)
    try:
        probe.connect(str(path))
    except OSError as exc:
        return "denied" if exc.errno in (errno.EACCES, errno.EPERM) else "refused"
    finally:
        probe.close()
    return "accepting"


def find_daemon(config: Config, *, path: Path | None = None, timeout_s: float = 10.0) -> DaemonClient | None:
    """A client of the daemon that owns ``config``'s device, or None when none runs.

    A daemon is used when its socket answers and either no device is configured
    (the daemon's stands in) or it owns the configured one.  A missing or stale
    socket means no daemon.

    Raises
    ------
    DaemonError
        When a daemon runs there but refuses this user (socket permissions or its
        peer-credential check), so that a capture does not fight it for the board.
    """
    path = path or socket_path(config)
    if not path.is_socket():
        return None
    state = probe_socket(path)
    if state == "refused":
        return None
    refusal = (
        f"a capture daemon runs at {path} but refuses you (%s); ask to join its group, "
        "or pass --no-daemon and another --device"
    )
    if state == "denied":
        raise DaemonRefused(refusal % "permission denied on the socket", code="forbidden")
    client = DaemonClient(path, timeout_s=timeout_s)
    try:
        info = client.ping()
    except DaemonError as exc:
        client.close()
        if exc.status_code == 403:
            raise DaemonRefused(refusal % exc, status_code=403, code="forbidden") from None
        return None
    if config.device_configured and info.get("device_url") != config.device_url:
        client.close()
        return None
    return client
