"""Sweep files in a process that must outlive a full disk.

After a failed write (ENOSPC, EFBIG) :class:`~mpitof.capture.store.SweepWriter`
never touches that file's HDF5 objects again and keeps them alive: with HDF5
1.14/2.0, closing or freeing them can crash the process.  The file is left as a
killed writer leaves it, every frame flagged ``captured`` safe.  A one-shot
``mpitof capture`` exits right after; the daemon goes on, so before it resumes
such a file, :func:`detach_file` gives the file a new inode, because HDF5 would
hand the damaged handle to any later open of the old one.  A daemon holding
damaged handles ends with ``os._exit`` (:func:`mpitof.capture.store.damaged_handles`).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from mpitof.capture.files import replace_synced
from mpitof.capture.lock import SweepLock


def detach_file(path: Path) -> None:
    """Give ``path`` a new inode with the same bytes (a copy renamed over it).

    The file's lock is held meanwhile, so no other writer's file is ever replaced.

    Raises
    ------
    OSError
        If the copy cannot be written (the disk is still full); the file is unchanged.
    SweepLockedError
        If another process writes the file now; it is unchanged.
    """
    tmp = path.with_name(f"{path.name}.tmp-detach-{os.getpid()}")
    with SweepLock.acquire(path, action="copy"):
        try:
            shutil.copyfile(path, tmp)
            replace_synced(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
