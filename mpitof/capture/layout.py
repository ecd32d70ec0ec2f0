"""Opening a sweep file for reading, and checking its layout in one place.

Every reader of sweep files (:func:`~mpitof.capture.reader.load_sweep`, ``mpitof
inspect``, ``solve``, ``plot``, the daemon's start-up scan, the rewrite of a file
for resume) opens it through :func:`open_sweep_file`.  It answers quickly, with one
:class:`~mpitof.errors.StorageError`, for any file it cannot trust:

* **Truncated or damaged files** (:class:`~mpitof.errors.DamagedSweepFile`).  HDF5
  itself notices a file shorter than its superblock says.  The fallback to SWMR
  reading, which a file left by a killed writer needs, is taken only when the
  superblock says the file was opened for SWMR writing (or another process holds
  it), and then with at most :data:`SWMR_READ_ATTEMPTS` metadata read attempts:
  HDF5's default of 100, with a delay that doubles after each, turns one bad
  checksum into hours.
* **Files that are HDF5 but not a sweep this version can read**
  (:class:`~mpitof.errors.InvalidSweepFile`): a missing or mistyped dataset, lengths
  that disagree, sizes beyond the sensor and the frequency plan, an unknown
  ``@file_format``, soft links on the paths a reader follows, external links
  anywhere.  The rules are in ``docs/file-format.md`` ("Validation").

Nothing large is read here: only the per-slot vectors (at most
:data:`~mpitof.constants.MAX_FREQUENCY_INDEX` values each) and the attributes.

The superblock checks and the bounded SWMR read are in :mod:`mpitof.capture.swmr`,
the layout rules in :mod:`mpitof.capture.validate`; their public names are
re-exported here.
"""

from __future__ import annotations

import os
from pathlib import Path

import h5py

from mpitof.capture.swmr import SWMR_READ_ATTEMPTS, hdf5_reason, open_being_written
from mpitof.capture.validate import (
    DECOMPOSITION_ARRAYS,
    KNOWN_FILE_FORMATS,
    KNOWN_STATUSES,
    MAX_COMPONENTS,
    MAX_LINKS,
    SLOT_VECTORS,
    check_layout,
)
from mpitof.errors import DamagedSweepFile, StorageError

__all__ = [
    "DECOMPOSITION_ARRAYS",
    "KNOWN_FILE_FORMATS",
    "KNOWN_STATUSES",
    "MAX_COMPONENTS",
    "MAX_LINKS",
    "SLOT_VECTORS",
    "SWMR_READ_ATTEMPTS",
    "check_layout",
    "hdf5_reason",
    "open_sweep_file",
    "read_status",
]

def open_sweep_file(path: str | os.PathLike, *, repairable: bool = False) -> h5py.File:
    """Open a sweep file read-only, whether it is closed, being written, or was left
    by a writer that was killed, and check its layout.

    ``repairable=True`` is for a writer that is about to resume or rewrite the file:
    a slot flagged captured without a read-back frequency (left by an older mpitof)
    is then let through, because the writer clears it and captures it again.

    Returns
    -------
    h5py.File
        Open read-only (in SWMR mode for a file whose SWMR writer is running or was
        killed); the caller closes it.

    Raises
    ------
    StorageError
        If the file does not exist or is not a regular file.
    DamagedSweepFile
        If it is truncated or its HDF5 structures are damaged (within a second,
        never after HDF5's long retries).
    InvalidSweepFile
        If it is HDF5 but not a sweep file this version can read
        (:func:`check_layout`).
    """
    path = Path(path)
    if not path.exists():
        raise StorageError(f"{path}: no such file")
    if not path.is_file():
        raise StorageError(f"{path}: not a regular file (a sweep file is one .h5 file)")
    try:
        h5 = h5py.File(path, "r")
    except OSError as exc:
        h5 = open_being_written(path, exc)
    try:
        check_layout(h5, path, repairable=repairable)
    except (OSError, RuntimeError) as exc:  # a damaged object header, B-tree or heap
        h5.close()
        raise DamagedSweepFile(f"truncated or damaged file: {path}: {hdf5_reason(exc)}") from None
    except BaseException:
        h5.close()
        raise
    return h5


def read_status(path: str | os.PathLike) -> str:
    """Return ``/entry@status`` of a sweep file."""
    with open_sweep_file(path) as h5:
        return str(h5["entry"].attrs.get("status", ""))
