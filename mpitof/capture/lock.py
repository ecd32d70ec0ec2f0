"""One writer per sweep file: an exclusive lock held for the writer's lifetime.

HDF5's own file lock does not do this job: a SWMR writer gives it up when it
switches to SWMR mode (so that readers can open the file), and every change after
the capture replaces the file by a new inode (an atomic rename of a rewritten
copy), so a lock on the sweep file itself would not survive the first rewrite.

The lock is therefore a ``flock`` on a sidecar file beside the sweep,
``.<name>.lock``, which no rewrite touches.  It is held by the capture that creates
the file, by ``--resume`` (CLI and daemon) from before its rewrite until its final
rename, and by every other rewrite (storing a decomposition).  The kernel drops it
when the holder dies, even by ``kill -9``, so a stale lock file never blocks
anybody; its content (pid, host, command) only names the holder in the refusal.

The holder removes the lock file when it lets go.  A process that locked a lock
file which was removed meanwhile notices (its inode is no longer at the path) and
tries again, so two processes never both believe they hold the lock.
"""

from __future__ import annotations

import datetime as _dt
import errno
import fcntl
import json
import os
import re
import socket
import sys
from pathlib import Path
from typing import Any

from mpitof.errors import StorageError, SweepLockedError
from mpitof.printable import printable

#: How many times to retry when the lock file was removed under us.
_ATTEMPTS = 10

#: Temporary copies left beside a sweep by a rewrite (``.tmp-PID``) or by the
#: daemon's detach (``.tmp-detach-PID``).
_TEMPORARY = re.compile(r"\.tmp-(?:detach-)?(\d+)$")


def lock_path_for(path: str | os.PathLike) -> Path:
    """The sidecar lock file of a sweep file: ``.<name>.lock`` beside it."""
    path = Path(path)
    return path.with_name(f".{path.name}.lock")


def _printable(text: str, limit: int = 200) -> str:
    text = printable(text)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _command_line() -> str:
    argv = list(sys.argv) or ["python"]
    if os.path.basename(argv[0]) in ("mpitof", "__main__.py"):
        argv[0] = "mpitof"
    return _printable(" ".join(argv))


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists on this host (a zombie counts as alive)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def describe_holder(info: dict[str, Any] | None) -> str:
    """``pid 123 on host: mpitof capture ...`` from a lock file's content."""
    if not info or "pid" not in info:
        return "another process"
    text = f"pid {info['pid']}"
    if info.get("host"):
        text += f" on {_printable(str(info['host']), 64)}"
    if info.get("command"):
        text += f": {_printable(str(info['command']))}"
    return text


def _read_info(fd: int) -> dict[str, Any] | None:
    try:
        data = os.pread(fd, 4096, 0)
        info = json.loads(data.decode("utf-8"))
    except (OSError, ValueError):
        return None
    return info if isinstance(info, dict) else None


class SweepLock:
    """An exclusive lock on one sweep file (see the module docstring).

    Use :meth:`acquire`; call :meth:`release` when the writer is done (or use it as
    a context manager).  Releasing twice is harmless.
    """

    def __init__(self, path: Path, lock_path: Path, fd: int):
        self.path = path
        self.lock_path = lock_path
        self._fd: int | None = fd

    @classmethod
    def acquire(cls, path: str | os.PathLike, *, action: str = "write") -> "SweepLock":
        """Lock ``path`` for writing, without waiting.

        ``action`` names what the lock is for in an error message ("cannot
        ACTION path: ...").

        Stale temporary copies of ``path`` left by a rewrite that was killed
        (``<name>.tmp-PID`` whose process is gone) are removed once the lock is held.

        Raises
        ------
        SweepLockedError
            If another process (or another writer in this one) holds the lock; the
            message names the holder.
        StorageError
            If the lock file cannot be created (directory not writable...).
        """
        from mpitof.capture.store import _storage_error

        path = Path(path)
        lock_path = lock_path_for(path)
        for _ in range(_ATTEMPTS):
            try:
                fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            except FileNotFoundError:
                raise StorageError(f"cannot {action} {path}: directory {path.parent} does not exist") from None
            except PermissionError:
                try:  # someone else's lock file that we may read: flock works on it too
                    fd = os.open(lock_path, os.O_RDONLY | os.O_CLOEXEC)
                except OSError as exc:
                    raise _storage_error(action, path, exc) from None
            except OSError as exc:
                raise _storage_error(action, path, exc) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = describe_holder(_read_info(fd))
                os.close(fd)
                raise SweepLockedError(
                    f"{path} is being written by {holder}; wait until it finishes, or stop it first"
                ) from None
            except OSError as exc:
                os.close(fd)
                raise _storage_error(action, path, exc) from None
            try:
                same = os.stat(lock_path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # the holder removed it between our open and our lock
                os.close(fd)
                continue
            lock = cls(path, lock_path, fd)
            lock._write_info()
            remove_stale_copies(path)
            return lock
        raise StorageError(f"cannot lock {path}: its lock file {lock_path} keeps being replaced")

    def _write_info(self) -> None:
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "command": _command_line(),
            "since": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        }
        data = json.dumps(info).encode("utf-8")
        try:  # best effort: only the refusal's wording depends on it (a full disk may refuse)
            os.ftruncate(self._fd, 0)
            os.pwrite(self._fd, data, 0)
        except OSError:
            pass

    @property
    def held(self) -> bool:
        """Whether this object still holds the lock."""
        return self._fd is not None

    def release(self) -> None:
        """Remove the lock file (when it is still ours) and let go of the lock."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            if os.stat(self.lock_path).st_ino == os.fstat(fd).st_ino:
                os.unlink(self.lock_path)
        except OSError:
            pass  # gone already, or a read-only directory: the kernel lock goes anyway
        os.close(fd)

    def __del__(self) -> None:  # a writer dropped without finish() or close()
        try:
            self.release()
        except Exception:  # noqa: BLE001 - at interpreter exit os may be half gone
            pass

    def __enter__(self) -> "SweepLock":
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def lock_holder(path: str | os.PathLike) -> str | None:
    """Who holds the lock of ``path`` (``pid 123 on host: ...``), or None if nobody.

    For status displays and scanners; it takes and drops the lock to find out.
    """
    lock_path = lock_path_for(path)
    try:
        fd = os.open(lock_path, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
                return describe_holder(_read_info(fd))
            return None
        return None
    finally:
        os.close(fd)


def remove_stale_copies(path: str | os.PathLike) -> list[Path]:
    """Delete the temporary copies of ``path`` (``<name>.tmp-PID``,
    ``<name>.tmp-detach-PID``) whose process is gone.

    A rewrite killed before its rename leaves such a full-size copy; the original
    is intact.  Call it only while holding the file's lock.

    Returns
    -------
    list of Path
        The files removed.
    """
    path = Path(path)
    removed = []
    prefix = path.name + ".tmp-"
    try:
        names = [n for n in os.listdir(path.parent or ".") if n.startswith(prefix)]
    except OSError:
        return removed
    for name in names:
        found = _TEMPORARY.search(name)
        if found is None or found.start() != len(path.name):
            continue
        pid = int(found.group(1))
        if pid == os.getpid() or pid_alive(pid):
            continue
        try:
            (path.parent / name).unlink()
        except OSError:
            continue
        removed.append(path.parent / name)
    return removed
