"""The file-system side of sweep files.

Owns the one translation of OS and HDF5 write failures into
:class:`~mpitof.errors.StorageError` messages (:func:`storage_error`), a file's
identity (device and inode), the names used beside a file (empty leftovers, orphan
copies), the synced atomic replace, and the registry of HDF5 handles that a failed
write left damaged (:func:`keep_damaged`, :func:`damaged_handles`).
"""

from __future__ import annotations

import errno
import os
import re
from pathlib import Path
from typing import Any

from mpitof.errors import StorageError

#: HDF5 files whose writer hit a write error; kept alive, never closed (see
#: :meth:`~mpitof.capture.store.SweepWriter._abandon`).
_DAMAGED: list[Any] = []


def keep_damaged(handle: Any) -> None:
    """Keep ``handle`` (an HDF5 file, or the writer holding one) alive until the
    process ends: after a failed write it must never be closed or freed."""
    _DAMAGED.append(handle)


def damaged_handles() -> int:
    """How many HDF5 files this process holds after a failed write.

    A process holding any must leave with ``os._exit``: the interpreter's
    clean-up would free them, which can crash inside HDF5.
    """
    return len(_DAMAGED)


def storage_error(action: str, path: Path | str, exc: BaseException) -> StorageError:
    """A one-line StorageError for a failed ``action`` on ``path``: why it failed, in plain words."""
    err = getattr(exc, "errno", None)
    if err is None:  # HDF5 puts the errno in its message
        found = re.search(r"errno = (\d+)", str(exc))
        err = int(found.group(1)) if found else None
    if err == errno.ENOSPC or "No space" in str(exc):
        why = "the disk is full"
    elif err == errno.EFBIG or "File too large" in str(exc):
        why = "the file size limit was reached"
    elif err in (errno.EACCES, errno.EPERM) or "ermission" in str(exc):
        why = "permission denied"
    elif err == errno.EROFS:
        why = "the file system is read-only"
    else:
        why = str(exc) or type(exc).__name__
    return StorageError(f"cannot {action} {path}: {why}")


def file_identity(path: Path) -> tuple[int, int]:
    """``(st_dev, st_ino)`` of ``path``: which file the name points at now."""
    st = os.stat(path)
    return st.st_dev, st.st_ino


def never_held_a_frame(path: str | os.PathLike) -> bool:
    """Whether ``path`` is an empty regular file (0 bytes), which a create that
    failed on a full disk, or was killed at once, leaves; a new capture may replace
    it, as it holds nothing."""
    try:
        st = os.lstat(path)
    except OSError:
        return False
    import stat as _stat

    return _stat.S_ISREG(st.st_mode) and st.st_size == 0


def orphan_path(path: str | os.PathLike) -> Path:
    """A free name beside ``path`` for a writer's frames when ``path`` itself was
    replaced by another program: ``<stem>.orphan-<pid><suffix>``."""
    path = Path(path)
    for i in range(1000):
        tail = f"-{i}" if i else ""
        candidate = path.with_name(f"{path.stem}.orphan-{os.getpid()}{tail}{path.suffix}")
        if not os.path.lexists(candidate):
            return candidate
    raise StorageError(f"no free name beside {path} for this capture's frames")


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def replace_synced(tmp: Path, path: Path) -> None:
    """Sync ``tmp``, rename it over ``path`` atomically, and sync the directory, so
    that after a crash ``path`` is either the old file or the whole new one."""
    _fsync(tmp)
    os.replace(tmp, path)
    _fsync(path.parent)
