"""One daemon per device: an exclusive ``fcntl.flock`` on a lock file named for it.

The lock lives as long as the open file (the kernel drops it when the process
dies, even by ``kill -9``), so a lock file left behind never blocks a restart.  The
file holds the owner's pid and device URL, to name it in the refusal.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import re
from pathlib import Path

from mpitof.errors import DaemonError


def lock_path(directory: Path, device_url: str) -> Path:
    """The lock file of ``device_url`` in ``directory``: a readable slug of the URL
    without its query, plus a hash of the whole URL (``device-usb-1209-0001-<hash>.lock``)."""
    slug = re.sub(r"[^A-Za-z0-9]+", "-", device_url.split("?", 1)[0]).strip("-")[:40]
    digest = hashlib.sha256(device_url.encode()).hexdigest()[:12]
    return Path(directory) / f"device-{slug}-{digest}.lock"


class DeviceLock:
    """An exclusive lock that one daemon holds on one device for its lifetime.

    Parameters
    ----------
    path : Path
        The lock file (see :func:`lock_path`); created if missing.
    device_url : str
        Written into the file with the pid, for the message another daemon gets.
    """

    def __init__(self, path: Path, device_url: str):
        self.path = Path(path)
        self.device_url = device_url
        self._fd: int | None = None

    def acquire(self) -> None:
        """Take the lock, or refuse at once (never waits).

        Raises
        ------
        DaemonError
            If another process holds it (the message names its pid), or the lock
            file cannot be created.
        """
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise DaemonError(f"cannot create lock file {self.path}: {exc.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = _read_owner(fd)
            os.close(fd)
            raise DaemonError(
                f"another mpitof daemon{owner} already owns device {self.device_url} (lock {self.path})"
            ) from None
        except OSError as exc:
            os.close(fd)
            raise DaemonError(f"cannot lock {self.path}: {exc.strerror}") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()} {self.device_url}\n".encode())
        self._fd = fd

    def release(self) -> None:
        """Drop the lock (the file stays; it means nothing without the lock).  Idempotent."""
        if self._fd is None:
            return
        try:
            os.ftruncate(self._fd, 0)
        except OSError:
            pass
        fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> DeviceLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _read_owner(fd: int) -> str:
    try:
        text = os.pread(fd, 200, 0).decode(errors="replace").split()
    except OSError:
        return ""
    return f" (pid {text[0]})" if text and text[0].isdigit() else ""
