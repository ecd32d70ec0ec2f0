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

The sockets are made in :mod:`~mpitof.daemon.sockets`; the connections on them are
bounded and timed by :mod:`~mpitof.daemon.connections`.

SIGTERM or SIGINT: ``STOPPING=1``, the capture finishes the frame in flight and
marks its file ``aborted``, the solver worker stops (its file is only ever replaced
atomically), the HTTP server closes, the socket file is removed, exit 0.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mpitof.extras import needs

with needs("daemon", "mpitof.daemon.server"):
    import uvicorn

from mpitof.capture.files import damaged_handles
from mpitof.config import Config
from mpitof.daemon import SOCKET_NAME
from mpitof.daemon.app import create_app
from mpitof.daemon.connections import (
    ConnectionLimits,
    LoopErrors,
    PeerCredProtocol,
    fit_connection_caps,
)
from mpitof.daemon.lock import DeviceLock, prepare_lock_directory
from mpitof.daemon.logs import log_event, setup_logging
from mpitof.daemon.notify import Notifier
from mpitof.daemon.security import PeerPolicy, read_token, resolve_group
from mpitof.daemon.service import CaptureService
from mpitof.daemon.sockets import (
    ACCEPT_BATCH,
    UNIX_BACKLOG,
    bind_tcp_socket,
    bind_unix_socket,
    is_loopback,
    prepare_socket_directory,
    remove_socket,
)
from mpitof.daemon.state import Journal
from mpitof.errors import ConfigError

#: Shortest time between two ``STATUS=`` updates to systemd, seconds (sent when it changes).
_STATUS_PERIOD_S = 0.5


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
            remove_socket(paths["socket"], inode)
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
