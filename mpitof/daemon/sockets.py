"""The daemon's listening sockets: the control socket's directory, the Unix socket
(mode 0660, the allowed group), the optional TCP port, and removing the socket file
at exit.

A socket file that nobody accepts on is stale (left by a crash) and is replaced;
one that answers belongs to another daemon, and binding it is refused.
"""

from __future__ import annotations

import contextlib
import errno
import ipaddress
import os
import socket
import stat
from pathlib import Path

from mpitof.daemon.logs import log_event
from mpitof.errors import DaemonError

#: Connections the event loop accepts in one go on a listener (and the listen
#: backlog): a burst over a cap holds this many descriptors until they are closed.
ACCEPT_BATCH = 64
#: Listen backlog of the Unix socket: connections the kernel holds before the daemon
#: accepts them (they cost the daemon no descriptor).  A full backlog makes a
#: client's non-blocking ``connect()`` fail with EAGAIN at once, so it is kept deep.
UNIX_BACKLOG = 1024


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


def remove_socket(path: Path, inode: int) -> None:
    """Remove the socket file at ``path`` if it is still the one of ``inode`` (ours)."""
    try:
        if os.stat(path).st_ino == inode:
            os.unlink(path)
    except OSError:
        pass
