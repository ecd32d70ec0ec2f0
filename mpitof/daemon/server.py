"""Start-up and shut-down of the daemon: lock, socket, service, HTTP server, signals.

Start-up, in order (each step refuses with one clear line):

1. resolve the data root, the state directory and the allowed group;
2. take the device lock (:mod:`~mpitof.daemon.lock`, on the device's normalised
   identity in the system-wide lock directory): a second daemon for the same
   device stops here;
3. bind the control socket ``<socket_directory>/mpitof.sock`` with mode 0660 and
   the allowed group.  A socket file that nobody accepts on is stale (left by a
   crash) and is replaced; one that answers belongs to another daemon: refused;
4. recover the journal, start the capture and solver threads;
5. serve HTTP with uvicorn on the pre-bound socket(s), then tell systemd
   ``READY=1`` and keep ``STATUS=`` and ``WATCHDOG=1`` coming.

Connections are bounded (:class:`PeerCredProtocol`): each listener has its own cap
(``[daemon] max_connections_unix`` and ``max_connections_tcp``, so a TCP flood
never takes the Unix socket's share), the caps are fitted under the process's
file-descriptor limit (``RLIMIT_NOFILE``, raised to its hard limit when needed),
and a connection that has not sent a request's headers within
``header_timeout_s`` is closed.  Errors of the event loop itself (``accept()``
failing with ``EMFILE``) are JSON log lines, at most one per kind every
:data:`LOOP_ERROR_PERIOD_S`.

SIGTERM or SIGINT: ``STOPPING=1``, the capture finishes the frame in flight and
marks its file ``aborted``, the solver worker stops (its file is only ever replaced
atomically), the HTTP server closes, the socket file is removed, exit 0.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import ipaddress
import logging
import os
import resource
import signal
import socket
import stat
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from mpitof.capture.store import damaged_handles
from mpitof.config import Config
from mpitof.daemon import SOCKET_NAME
from mpitof.daemon.app import LISTENER_KEY, PEER_KEY, create_app, raw_error_response
from mpitof.daemon.lock import DeviceLock, prepare_lock_directory
from mpitof.daemon.logs import log_event, setup_logging
from mpitof.daemon.notify import Notifier
from mpitof.daemon.security import Peer, PeerPolicy, peer_credentials, read_token, resolve_group
from mpitof.daemon.service import CaptureService
from mpitof.daemon.state import Journal
from mpitof.errors import ConfigError, DaemonError

#: Shortest time between two ``STATUS=`` updates to systemd, seconds (sent when it changes).
_STATUS_PERIOD_S = 0.5
#: A peer whose credentials could not be read: refused by every policy.
_UNKNOWN_PEER = Peer(pid=-1, uid=-1, gid=-1, groups=frozenset())
#: Connections the event loop accepts in one go on a listener (and the listen
#: backlog): a burst over a cap holds this many descriptors until they are closed.
ACCEPT_BATCH = 64
#: Listen backlog of the Unix socket: connections the kernel holds before the daemon
#: accepts them (they cost the daemon no descriptor).  A full backlog makes a
#: client's non-blocking ``connect()`` fail with EAGAIN at once, so it is kept deep.
UNIX_BACKLOG = 1024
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
    :class:`~mpitof.daemon.app.GuardMiddleware` reads them for every request.  A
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


class DaemonServer(uvicorn.Server):
    """uvicorn's server with the daemon's signal handling and systemd notifications."""

    def __init__(self, config: uvicorn.Config, *, service: CaptureService, notifier: Notifier):
        super().__init__(config)
        self.service = service
        self.notifier = notifier
        self._watch: asyncio.Task | None = None

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        # The daemon installs its own handlers (see run_daemon): uvicorn's would
        # re-raise SIGTERM after the shutdown and end the process with its status.
        yield

    async def startup(self, sockets: list[socket.socket] | None = None) -> None:
        asyncio.get_running_loop().set_exception_handler(LoopErrors())
        await super().startup(sockets=sockets)
        for sock in sockets or []:
            if sock.family == socket.AF_UNIX:
                # asyncio set the backlog to its accept batch (ACCEPT_BATCH); the
                # kernel's queue may be deeper without costing descriptors.
                sock.listen(UNIX_BACKLOG)
        if self.started:
            self._watch = asyncio.get_running_loop().create_task(self._notify_loop())

    async def shutdown(self, sockets: list[socket.socket] | None = None) -> None:
        if self._watch is not None:
            self._watch.cancel()
        await super().shutdown(sockets=sockets)

    async def _notify_loop(self) -> None:
        """READY=1 once, then STATUS= and WATCHDOG=1 from the event loop itself, so that
        a stuck loop or a dead capture/solver thread stops the watchdog pings."""
        self.notifier.notify(READY=1, STATUS=self.service.status_line(), MAINPID=os.getpid())
        log_event("ready", pid=os.getpid(), socket=str(self.service.socket_path))
        watchdog = self.notifier.watchdog_interval_s
        period = min(watchdog, _STATUS_PERIOD_S) if watchdog else _STATUS_PERIOD_S
        last_status = 0.0
        last_line = ""
        while True:
            await asyncio.sleep(period)
            now = time.monotonic()
            if watchdog and self.service.healthy():
                self.notifier.notify(WATCHDOG=1)
            if now - last_status >= _STATUS_PERIOD_S:
                line = self.service.status_line()
                if line != last_line:  # a change goes out at the next tick, then rests
                    self.notifier.notify(STATUS=line)
                    last_line = line
                    last_status = now


# --------------------------------------------------------------------------- sockets


def prepare_socket_directory(directory: Path, gid: int) -> Path:
    """Create the socket directory (mode 0750, group ``gid``) if it is missing.

    Raises
    ------
    DaemonError
        If it cannot be created or is not a writable directory.
    """
    directory = Path(directory).expanduser().absolute()
    if not directory.exists():
        try:
            directory.mkdir(mode=0o750, parents=True)
        except OSError as exc:
            raise DaemonError(
                f"cannot create socket directory {directory}: {exc.strerror}; "
                "set [daemon] socket_directory to a directory you may write"
            ) from None
        with contextlib.suppress(OSError):
            os.chown(directory, -1, gid)
    if not directory.is_dir():
        raise DaemonError(f"socket directory {directory} is not a directory")
    if not os.access(directory, os.W_OK | os.X_OK):
        raise DaemonError(f"socket directory {directory} is not writable; set [daemon] socket_directory")
    return directory


def bind_unix_socket(path: Path, gid: int) -> tuple[socket.socket, int]:
    """Bind and listen on the control socket, replacing a stale one.

    Returns
    -------
    (socket, inode)
        The listening socket, and the inode of its file (to remove only our own at exit).

    Raises
    ------
    DaemonError
        If another daemon answers on ``path``, or ``path`` is something other than
        a socket, or it cannot be bound.
    """
    path = Path(path)
    if os.path.lexists(path):
        mode = os.lstat(path).st_mode
        if not stat.S_ISSOCK(mode):
            raise DaemonError(f"{path} exists and is not a socket; remove it or set [daemon] socket_directory")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        probe.settimeout(1.0)
        try:
            probe.connect(str(path))
        except (ConnectionRefusedError, FileNotFoundError):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)
            log_event("stale_socket_replaced", socket=str(path))
        except OSError as exc:
            if exc.errno == errno.ETIMEDOUT or isinstance(exc, TimeoutError):
                raise DaemonError(f"another mpitof daemon is listening on {path} (busy); stop it first") from None
            raise DaemonError(f"cannot check the existing socket {path}: {exc.strerror or exc}") from None
        else:
            raise DaemonError(
                f"another mpitof daemon is listening on {path}; stop it first (systemctl stop mpitof) "
                "or set another [daemon] socket_directory"
            )
        finally:
            probe.close()
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old_umask = os.umask(0o177)  # no moment with a mode wider than 0600
    try:
        sock.bind(str(path))
    except OSError as exc:
        sock.close()
        raise DaemonError(f"cannot bind the control socket {path}: {exc.strerror}") from None
    finally:
        os.umask(old_umask)
    try:
        os.chown(path, -1, gid)
    except OSError as exc:
        log_event("socket_group_unchanged", level=30, socket=str(path), gid=gid, error=exc.strerror)
    os.chmod(path, 0o660)
    sock.listen(ACCEPT_BATCH)
    sock.setblocking(False)
    return sock, os.stat(path).st_ino


def bind_tcp_socket(host: str, port: int) -> socket.socket:
    """Bind and listen on the optional TCP port.

    Raises
    ------
    DaemonError
        If the address is taken or cannot be bound.
    """
    try:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = socket.create_server((host, port), family=family, backlog=ACCEPT_BATCH, reuse_port=False)
    except OSError as exc:
        raise DaemonError(f"cannot listen on TCP {host}:{port}: {exc.strerror}") from None
    sock.setblocking(False)
    return sock


def is_loopback(host: str) -> bool:
    """Whether a listen address is a loopback one (``127.0.0.0/8``, ``::1``, ``localhost``)."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _remove_socket(path: Path, inode: int) -> None:
    try:
        if os.stat(path).st_ino == inode:
            os.unlink(path)
    except OSError:
        pass


# --------------------------------------------------------------------------- running


def daemon_paths(config: Config) -> dict[str, Path]:
    """Where the daemon of ``config`` keeps things: ``socket``, ``data_root``,
    ``state`` and ``lock`` (the lock directory; absolute paths)."""
    d = config.daemon
    data_root = Path(d.data_root or config.output.directory).expanduser().resolve()
    socket_dir = Path(d.socket_directory).expanduser().absolute()
    state = Path(d.state_directory).expanduser().absolute() if d.state_directory else data_root / ".mpitof"
    return {
        "socket": socket_dir / SOCKET_NAME,
        "data_root": data_root,
        "state": state,
        "lock": Path(d.lock_directory).expanduser().absolute(),
    }


def run_daemon(config: Config, *, notifier: Notifier | None = None) -> int:
    """Run the daemon in the foreground until SIGTERM or SIGINT; return the exit code.

    Raises
    ------
    DaemonError
        Another daemon owns the device or the socket; the socket cannot be bound.
    ConfigError
        TCP enabled without a usable token file; an unknown allowed group.
    StorageError
        The data root or the state directory cannot be written.
    """
    from mpitof.capture.output import prepare_directory

    d = config.daemon
    setup_logging(access_log=d.access_log)
    notifier = notifier or Notifier()
    paths = daemon_paths(config)
    gid = resolve_group(d.allowed_group)
    token = None
    if d.tcp_enabled:
        if d.tcp_token_file is None:
            raise ConfigError("[daemon] tcp_enabled needs tcp_token_file (a file holding the bearer token)")
        token = read_token(d.tcp_token_file)
    prepare_directory(paths["data_root"])
    prepare_socket_directory(paths["socket"].parent, gid)
    if not hasattr(socket, "SO_PEERCRED"):
        log_event("no_peer_credentials", level=30, note="access is controlled by the socket's mode and group only")
    prepare_lock_directory(paths["lock"])
    lock = DeviceLock(paths["lock"], config.device_url)
    lock.acquire()
    service: CaptureService | None = None
    sockets: list[socket.socket] = []
    inode = -1
    try:
        unix_sock, inode = bind_unix_socket(paths["socket"], gid)
        sockets.append(unix_sock)
        if d.tcp_enabled:
            tcp = bind_tcp_socket(d.tcp_host, d.tcp_port)
            sockets.append(tcp)
            log_event("tcp_listening", host=d.tcp_host, port=tcp.getsockname()[1], auth="bearer token")
            if not is_loopback(d.tcp_host):
                log_event(
                    "tcp_not_loopback", level=30, host=d.tcp_host,
                    note="the API is reachable from the network with the bearer token only, in clear text; "
                    "bind to 127.0.0.1 or put a TLS proxy in front",
                )
        journal = Journal(paths["state"])
        service = CaptureService(config, data_root=paths["data_root"], journal=journal, socket_path=paths["socket"])
        log_event(
            "starting",
            pid=os.getpid(),
            device=config.device_url,
            socket=str(paths["socket"]),
            data_root=str(paths["data_root"]),
            journal=str(journal.path),
            resume_incomplete=d.resume_incomplete,
        )
        service.start()
        app = create_app(
            service, policy=PeerPolicy(gid), max_body_bytes=d.max_body_bytes, token=token,
            body_timeout_s=d.body_timeout_s,
        )
        caps = fit_connection_caps(d.max_connections_unix, d.max_connections_tcp if d.tcp_enabled else None)
        limits = ConnectionLimits(caps, d.header_timeout_s)
        service.connections = limits
        protocol = type("DaemonProtocol", (PeerCredProtocol,), {"limits": limits})
        server = DaemonServer(
            uvicorn.Config(
                app,
                http=protocol,
                # uvicorn's own bound on connections and requests in flight; the
                # listeners' caps keep below it (uvicorn would answer in plain text).
                limit_concurrency=caps["unix"] + caps["tcp"] + 1,
                backlog=ACCEPT_BATCH,
                ws="none",
                lifespan="off",
                loop="asyncio",
                log_config=None,
                access_log=d.access_log,
                timeout_keep_alive=5,
                timeout_graceful_shutdown=1,
                server_header=False,
            ),
            service=service,
            notifier=notifier,
        )
        _install_signal_handlers(server, service, notifier)
        server.run(sockets=sockets)
    finally:
        clean = True
        if service is not None:
            notifier.notify(STOPPING=1, STATUS="stopping: closing files")
            clean = service.close(d.stop_timeout_s)
        for sock in sockets:
            with contextlib.suppress(OSError):
                sock.close()
        if inode >= 0:
            _remove_socket(paths["socket"], inode)
        lock.release()
        log_event("stopped", clean=clean)
        notifier.close()
    if damaged_handles():
        # Every file is consistent on disk; only HDF5 objects damaged by a failed
        # write (full disk) remain in memory, and the interpreter's teardown would
        # free them and crash (see mpitof.daemon.writer).
        sys.stderr.flush()
        os._exit(0)
    return 0


def _install_signal_handlers(server: DaemonServer, service: CaptureService, notifier: Notifier) -> None:
    def handler(signum: int, _frame: Any) -> None:
        name = signal.Signals(signum).name
        if service.stopping:
            log_event("signal_again", signal=name)
            return
        log_event("signal", signal=name)
        notifier.notify(STOPPING=1, STATUS=f"stopping ({name}): finishing the frame in flight")
        service.request_stop()
        server.should_exit = True

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, handler)
