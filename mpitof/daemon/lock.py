"""One daemon per device: ``fcntl.flock`` on lock files named for the device's identity.

The identity is normalised from the URL (:func:`device_identity`), so that two
spellings of one device take the same lock:

* ``usb://VID:PID?serial=SN``: the ID as numbers (``usb://1209:1`` is
  ``usb://1209:0001``; an empty ``usb://`` is the board's default ID) and the serial
  number.  A daemon for one serial number holds the ID's lock *shared* and the
  serial number's *exclusive*; a daemon for "any board with this ID" holds the ID's
  lock exclusive, so it excludes every other daemon on that ID, and two daemons
  on two boards of the same ID (two serial numbers) run side by side;
* ``serial:///dev/...`` or a plain path: the port's real path (``/dev/serial/by-id/...``
  and ``/dev/ttyUSB0`` are one port), without the baud rate;
* ``socket://``/``rfc2217://HOST:PORT``: the address, with the host resolved
  (``localhost`` is ``127.0.0.1``);
* ``emulator*://SCENE?OPTIONS``: the scheme, the scene and the sorted options.

The lock files live in ``[daemon] lock_directory`` (``/run/lock/mpitof``), one
directory for the whole system whatever each daemon's socket directory.  A lock
lives as long as its open file (the kernel drops it when the process dies, even by
``kill -9``), so a lock file left behind never blocks a restart.  The file holds the
owner's pid and device URL, to name it in the refusal.
"""

from __future__ import annotations

import dataclasses
import errno
import fcntl
import hashlib
import os
import re
import socket
import stat
import urllib.parse
from pathlib import Path

from mpitof.errors import DaemonError


@dataclasses.dataclass(frozen=True)
class LockKey:
    """One lock a daemon takes for its device.

    Attributes
    ----------
    identity : str
        The normalised identity, e.g. ``usb:1209:0001`` or ``serial:/dev/ttyUSB0``.
    exclusive : bool
        Exclusive (one holder) or shared (several holders, no exclusive one).
    """

    identity: str
    exclusive: bool = True


def device_identity(url: str) -> list[LockKey]:
    """The locks that a daemon owning ``url`` takes, in the order it takes them.

    Raises
    ------
    ConfigError, DeviceNotFound
        For a URL that names no device (bad USB ID, unknown scheme).
    """
    from mpitof.driver.urls import parse_usb_id, query_options

    url = url.strip()
    if "://" not in url:
        return [LockKey(f"serial:{_real_device(url)}")]
    scheme = url.split("://", 1)[0].lower()
    parts = urllib.parse.urlsplit(url)
    if scheme == "usb":
        vid, pid = parse_usb_id(url, parts.netloc)
        usb_id = f"usb:{vid:04x}:{pid:04x}"
        serial = query_options(url, parts.query).get("serial")
        if serial:
            return [LockKey(usb_id, exclusive=False), LockKey(f"{usb_id}:serial={serial}")]
        return [LockKey(usb_id)]
    if scheme == "serial":
        return [LockKey(f"serial:{_real_device(parts.netloc + parts.path)}")]
    if scheme in ("socket", "rfc2217"):
        return [LockKey(f"tcp:{_address(parts)}")]
    if scheme.startswith("emulator"):
        options = sorted(urllib.parse.parse_qsl(parts.query, keep_blank_values=True))
        query = urllib.parse.urlencode(options)
        scene = parts.netloc.lower() or "paper"
        return [LockKey(f"{scheme}:{scene}" + (f"?{query}" if query else ""))]
    return [LockKey(f"url:{url}")]


def _real_device(path: str) -> str:
    return os.path.realpath(path) if path else path


def _address(parts: urllib.parse.SplitResult) -> str:
    host = (parts.hostname or "").lower()
    try:
        port = parts.port
    except ValueError:
        port = None
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
        host = sorted(info[4][0] for info in infos)[0]
    except (OSError, UnicodeError):
        pass
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def lock_path(directory: Path, identity: str) -> Path:
    """The lock file of a device identity in ``directory``: a readable slug plus a
    hash of the identity (``device-usb-1209-0001-<hash>.lock``)."""
    slug = re.sub(r"[^A-Za-z0-9]+", "-", identity).strip("-")[:40]
    digest = hashlib.sha256(identity.encode()).hexdigest()[:12]
    return Path(directory) / f"device-{slug}-{digest}.lock"


def prepare_lock_directory(directory: Path) -> Path:
    """Create the system-wide lock directory if it is missing (mode 1777 with the
    sticky bit, like ``/run/lock``, so that daemons of several users share it).

    Raises
    ------
    DaemonError
        If it cannot be created, or is not a directory.
    """
    directory = Path(directory).expanduser().absolute()
    if not directory.exists():
        try:
            directory.mkdir(parents=True)
            os.chmod(directory, 0o1777)
        except FileExistsError:
            pass
        except OSError as exc:
            raise DaemonError(
                f"cannot create the lock directory {directory}: {exc.strerror}; "
                "set [daemon] lock_directory to a directory every daemon of this machine can write"
            ) from None
    if not directory.is_dir():
        raise DaemonError(f"the lock directory {directory} is not a directory; set [daemon] lock_directory")
    return directory


class DeviceLock:
    """The locks that one daemon holds on one device for its lifetime.

    Parameters
    ----------
    directory : Path
        The lock directory (``[daemon] lock_directory``).
    device_url : str
        The device; its identity (:func:`device_identity`) names the lock files, and
        the URL is written into them with the pid, for the message another daemon gets.
    """

    def __init__(self, directory: Path, device_url: str):
        self.directory = Path(directory)
        self.device_url = device_url
        self.keys = device_identity(device_url)
        self.paths = [lock_path(self.directory, key.identity) for key in self.keys]
        self._fds: list[int] = []

    @property
    def path(self) -> Path:
        """The lock file of the most specific identity."""
        return self.paths[-1]

    def acquire(self) -> None:
        """Take every lock, or refuse at once (never waits) and hold none.

        Raises
        ------
        DaemonError
            If another daemon holds one (the message names its pid), or a lock
            file cannot be created.
        """
        try:
            for key, path in zip(self.keys, self.paths, strict=True):
                self._fds.append(self._take(key, path))
        except BaseException:
            self.release()
            raise
        for fd in self._fds:
            try:
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"{os.getpid()} {self.device_url}\n".encode(), 0)
            except OSError:  # opened read-only (another user's file): the lock holds all the same
                pass

    def _take(self, key: LockKey, path: Path) -> int:
        try:
            fd = _open_lock_file(path)
        except OSError as exc:
            raise DaemonError(
                f"cannot create lock file {path}: {exc.strerror}; set [daemon] lock_directory"
            ) from None
        try:
            fcntl.flock(fd, (fcntl.LOCK_EX if key.exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = _read_owner(fd)
            os.close(fd)
            raise DaemonError(
                f"another mpitof daemon{owner} already owns device {self.device_url} "
                f"(identity {key.identity}; lock {path})"
            ) from None
        except OSError as exc:
            os.close(fd)
            raise DaemonError(f"cannot lock {path}: {exc.strerror}") from None
        return fd

    def release(self) -> None:
        """Drop every lock (the files stay; they mean nothing without the lock).  Idempotent."""
        while self._fds:
            fd = self._fds.pop()
            try:
                os.ftruncate(fd, 0)
            except OSError:
                pass
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def __enter__(self) -> DeviceLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _open_lock_file(path: Path) -> int:
    """Open (creating) a lock file; another user's file in the sticky directory is
    opened read-only, which is enough for ``flock``."""
    flags = os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW
    try:
        fd = os.open(path, os.O_RDWR | flags, 0o644)
    except PermissionError:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC | os.O_NOFOLLOW)
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise OSError(errno.EINVAL, "not a regular file")
    return fd


def _read_owner(fd: int) -> str:
    try:
        text = os.pread(fd, 400, 0).decode(errors="replace").split()
    except OSError:
        return ""
    if not text or not text[0].isdigit():
        return ""
    return f" (pid {text[0]}" + (f", {text[1]})" if len(text) > 1 else ")")
