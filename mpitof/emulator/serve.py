"""Serve an emulated board on a pseudo-terminal or a loopback TCP port.

Each server runs one daemon thread that pumps bytes, and nothing else, between
its link (a pty master or a TCP connection) and a board-like object: the board of
:mod:`mpitof.emulator.board`, or a fault-injecting wrapper in front of it.  Such an
object has ``write(data)``, ``read(max_bytes) -> bytes`` (maybe ``b""``) and
``reset()``, and no threads of its own; only the server thread touches it.

The host opens the pty path with pyserial like a real port, and the TCP port with
pyserial's ``socket://`` handler, so the driver's real serial code runs.
"""

from __future__ import annotations

import logging
import os
import select
import socket
import threading
import tty
from typing import Protocol

_logger = logging.getLogger(__name__)

#: Most bytes moved in one step in either direction.
_CHUNK = 1 << 16
#: When the board has nothing to send, the pump looks again after this long,
#: doubling up to ``_IDLE_MAX_S`` while it stays idle (a board in real-time mode
#: has a frame ready only once the exposure is over).
_IDLE_MIN_S = 0.0005
_IDLE_MAX_S = 0.02
_JOIN_TIMEOUT_S = 5.0


class BoardLink(Protocol):
    """What a server needs from the emulated board (or a fault wrapper)."""

    def write(self, data: bytes) -> None: ...

    def read(self, max_bytes: int) -> bytes: ...

    def reset(self) -> None: ...


class _ByteServer:
    """A daemon thread that pumps bytes between a file descriptor and a board."""

    def __init__(self, link: BoardLink, name: str):
        self._link = link
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._stopping = threading.Event()
        self._closed = False
        #: The exception that stopped the pump, if one did (it is also logged).
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run_guarded, name=name, daemon=True)

    # -- life cycle ------------------------------------------------------------------

    def _start(self) -> None:
        self._thread.start()

    def _run_guarded(self) -> None:
        try:
            self._run()
        except BaseException as exc:  # noqa: BLE001 - reported, never swallowed silently
            self.error = exc
            _logger.exception("%s stopped", self._thread.name)

    def _run(self) -> None:
        raise NotImplementedError

    def _release(self) -> None:
        """Close the server's own descriptors (after the thread has stopped)."""

    @property
    def running(self) -> bool:
        """True while the pump thread is alive."""
        return self._thread.is_alive()

    def close(self) -> None:
        """Stop the pump thread and release the pty or socket.  Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stopping.set()
        try:
            os.write(self._wake_w, b"\0")
        except OSError:
            pass
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(_JOIN_TIMEOUT_S)
        self._release()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- pumping ---------------------------------------------------------------------

    def _drain_wake(self) -> None:
        try:
            while os.read(self._wake_r, 512):
                pass
        except BlockingIOError:
            pass

    def _discard_board_output(self) -> int:
        dropped = 0
        while chunk := self._link.read(_CHUNK):
            dropped += len(chunk)
        return dropped

    def _pump(self, fd: int, recv, send) -> None:
        """Move bytes both ways through ``fd`` until the peer goes or we stop.

        ``recv(n) -> bytes`` (``b""`` at end of stream) and ``send(view) -> int``
        must not block (``fd`` is non-blocking).
        """
        out = b""
        sent = 0
        idle_s = _IDLE_MIN_S
        while not self._stopping.is_set():
            if sent >= len(out):
                out, sent = self._link.read(_CHUNK), 0
            pending = sent < len(out)
            timeout = None if pending else idle_s
            readable, writable, _ = select.select(
                [fd, self._wake_r], [fd] if pending else [], [], timeout
            )
            if self._wake_r in readable:
                self._drain_wake()
                continue
            active = False
            if fd in readable:
                try:
                    data = recv(_CHUNK)
                except (BlockingIOError, InterruptedError):
                    data = None
                except (ConnectionError, OSError):
                    return
                if data == b"":
                    return
                if data:
                    self._link.write(data)
                    active = True
            if fd in writable:
                try:
                    sent += send(memoryview(out)[sent:])
                    active = True
                except (BlockingIOError, InterruptedError):
                    pass
                except (ConnectionError, OSError):
                    return
            idle_s = _IDLE_MIN_S if (active or pending) else min(2 * idle_s, _IDLE_MAX_S)


class PtyServer(_ByteServer):
    """Serve a board on a new pseudo-terminal.

    Parameters
    ----------
    link : board-like
        The emulated board (or a fault wrapper in front of it).

    Attributes
    ----------
    path : str
        The terminal device to open, e.g. ``/dev/pts/7``; it stays valid until
        :meth:`close`, across any number of opens and closes by clients.

    Notes
    -----
    The server keeps its own descriptor of the terminal side open, so a client
    closing the port does not hang up the pty, and sets the line to raw mode (no
    echo, no newline translation, no flow-control characters).
    """

    def __init__(self, link: BoardLink):
        super().__init__(link, "mpitof-pty-server")
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.path: str = os.ttyname(self._slave)
        self._start()

    def _run(self) -> None:
        master = self._master
        self._pump(master, lambda n: os.read(master, n), lambda view: os.write(master, view))

    def _release(self) -> None:
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def __repr__(self) -> str:
        return f"<PtyServer {self.path}>"


class TcpServer(_ByteServer):
    """Serve a board on a TCP port, one client at a time.

    Parameters
    ----------
    link : board-like
        The emulated board (or a fault wrapper in front of it).
    host : str
        Address to listen on; the loopback interface by default.
    port : int
        Port to listen on; 0 picks a free one.

    Attributes
    ----------
    port : int
        The port actually listened on; open it as ``socket://HOST:PORT``.

    Notes
    -----
    A second client waits in the listen backlog until the first disconnects.  When
    a new client is accepted, the replies still queued for the previous one are
    dropped, so the new client starts on a clean stream.

    Raises
    ------
    OSError
        If the address cannot be bound (port in use).
    """

    def __init__(self, link: BoardLink, host: str = "127.0.0.1", port: int = 0):
        if not 0 <= port <= 65535:
            raise ValueError(f"port must be in 0..65535, got {port}")
        super().__init__(link, "mpitof-tcp-server")
        self.host = host
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listener.bind((host, port))
            self._listener.listen(4)
        except OSError:
            self._listener.close()
            raise
        self._listener.setblocking(False)
        self.port: int = self._listener.getsockname()[1]
        #: How many clients have been accepted so far.
        self.connections = 0
        self._start()

    @property
    def url(self) -> str:
        """The pyserial URL of this server, ``socket://HOST:PORT``."""
        return f"socket://{self.host}:{self.port}"

    def _run(self) -> None:
        while not self._stopping.is_set():
            readable, _, _ = select.select([self._listener, self._wake_r], [], [])
            if self._wake_r in readable:
                self._drain_wake()
                continue
            try:
                client, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                continue
            with client:
                client.setblocking(False)
                client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self.connections += 1
                self._discard_board_output()
                self._pump(client.fileno(), client.recv, client.send)
            self._discard_board_output()

    def _release(self) -> None:
        self._listener.close()

    def __repr__(self) -> str:
        return f"<TcpServer {self.url}>"
