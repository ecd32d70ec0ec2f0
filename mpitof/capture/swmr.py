"""Reading HDF5 files that a SWMR writer holds or left behind, without HDF5's long waits.

Owns what :func:`~mpitof.capture.layout.open_sweep_file` needs below h5py's plain
open: the HDF5 superblock's consistency flags (was the file left open for SWMR
writing?), the SWMR read itself with at most :data:`SWMR_READ_ATTEMPTS` metadata read
attempts (``H5Pset_metadata_read_attempts``, reached through ctypes in the HDF5
library h5py loaded), and HDF5's one-line reasons (:func:`hdf5_reason`).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import glob
import os
import re
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py

from mpitof.errors import DamagedSweepFile, InvalidSweepFile, StorageError

#: Metadata read attempts of a SWMR reader (HDF5's default is 100, each waiting twice
#: as long as the one before: about 2**n ns in all, so 20 attempts wait ~1 ms).
SWMR_READ_ATTEMPTS = 20
_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_SUPERBLOCK_WRITE = 0x01  # file consistency flags of superblock version >= 2
_SUPERBLOCK_SWMR_WRITE = 0x04


def open_being_written(path: Path, first: OSError) -> h5py.File:
    """After a plain read-only open failed: open a file that a SWMR writer holds or
    left behind, or say why the file cannot be read."""
    reason = hdf5_reason(first)
    try:
        block = _superblock(path)
    except OSError as exc:
        raise StorageError(f"{path}: cannot read it: {exc.strerror or exc}") from None
    if block is None:
        raise InvalidSweepFile(f"not a valid sweep file: {path}: not an HDF5 file") from None
    if "truncated file" in reason:
        declared = re.search(r"stored_eof = (\d+)", reason)
        raise DamagedSweepFile(
            f"truncated or damaged file: {path}: it has {path.stat().st_size} bytes of the "
            f"{declared.group(1) if declared else block['eof']} its superblock declares (an interrupted "
            "copy?); copy it again from its source"
        ) from None
    swmr_written = block["version"] >= 3 and block["flags"] & _SUPERBLOCK_SWMR_WRITE
    locked = "lock" in reason and "file" in reason
    if not swmr_written:
        if locked:
            raise StorageError(
                f"{path}: another process is writing it (it holds the file's lock); try again when it has finished"
            ) from None
        if block["flags"] & _SUPERBLOCK_WRITE:
            raise DamagedSweepFile(
                f"truncated or damaged file: {path}: a writer that was not in SWMR mode left it open "
                "(not written by mpitof capture?)"
            ) from None
        raise DamagedSweepFile(f"truncated or damaged file: {path}: {reason}") from None
    try:
        return _open_swmr(path, locking=not locked)
    except (OSError, RuntimeError) as exc:
        raise DamagedSweepFile(f"truncated or damaged file: {path}: {hdf5_reason(exc)}") from None


def _open_swmr(path: Path, *, locking: bool) -> h5py.File:
    """Open ``path`` as a SWMR reader with bounded metadata read attempts."""
    fapl = h5py.h5p.create(h5py.h5p.FILE_ACCESS)
    fapl.set_libver_bounds(h5py.h5f.LIBVER_EARLIEST, h5py.h5f.LIBVER_LATEST)
    if not locking:  # another process holds HDF5's lock; a SWMR reader does not need it
        fapl.set_file_locking(False, True)
    if not _limit_read_attempts(fapl, SWMR_READ_ATTEMPTS):
        raise StorageError(
            f"{path}: its SWMR writer is running or was killed, and reading it safely needs HDF5's "
            "H5Pset_metadata_read_attempts, which mpitof cannot reach in this HDF5"
        )
    fid = h5py.h5f.open(os.fsencode(path), h5py.h5f.ACC_RDONLY | h5py.h5f.ACC_SWMR_READ, fapl=fapl)
    return h5py.File(fid)


def hdf5_reason(exc: BaseException) -> str:
    """HDF5's one-line reason without h5py's 'Unable to ... (' wrapper."""
    text = " ".join(str(exc).split()).strip("'\"")
    if "(" in text and text.endswith(")"):
        text = text[text.index("(") + 1 : -1]
    return text or type(exc).__name__


def _superblock(path: Path) -> dict[str, int] | None:
    """Version, consistency flags and declared end of file of the HDF5 superblock, or
    None if ``path`` has no HDF5 signature (at 0, 512, 1024, ... as HDF5 looks).

    Raises
    ------
    OSError
        If the file cannot be read.
    """
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        offset = 0
        while offset + 64 <= max(size, 64):
            f.seek(offset)
            head = f.read(64)
            if head[:8] == _SIGNATURE:
                break
            offset = 512 if offset == 0 else offset * 2
        else:
            return None
    if len(head) < 12:
        return None
    version = head[8]
    if version >= 2:  # signature, version, sizes of offsets and lengths, flags, addresses
        offsets = head[9]
        if offsets != 8 or len(head) < 12 + 4 * 8:
            return {"version": version, "flags": head[11], "eof": 0}
        _base, _ext, eof, _root = struct.unpack("<4Q", head[12:44])
        return {"version": version, "flags": head[11], "eof": eof}
    return {"version": version, "flags": 0, "eof": 0}


_ATTEMPTS_SETTER: Any = None


def _limit_read_attempts(fapl: h5py.h5p.PropFAID, attempts: int) -> bool:
    """Call ``H5Pset_metadata_read_attempts`` on ``fapl`` (h5py does not wrap it) in
    the HDF5 library h5py itself uses; return whether that worked.

    Without the bound a SWMR read of a damaged file could wait for hours, so the
    caller refuses the read when this returns False.
    """
    global _ATTEMPTS_SETTER
    if _ATTEMPTS_SETTER is None:
        _ATTEMPTS_SETTER = _find_attempts_setter() or False
    return bool(_ATTEMPTS_SETTER) and _ATTEMPTS_SETTER(fapl.id, attempts) >= 0


def _loaded_hdf5_libraries() -> Iterator[str]:
    try:  # the library h5py loaded, by its path in this process's memory map
        with open("/proc/self/maps") as maps:
            seen = []
            for line in maps:
                name = line.rsplit(None, 1)[-1] if "/" in line else ""
                if "libhdf5" in os.path.basename(name) and "_hl" not in name and name not in seen:
                    seen.append(name)
                    yield name
    except OSError:
        pass
    here = os.path.dirname(os.path.dirname(h5py.__file__))
    yield from sorted(glob.glob(os.path.join(here, "h5py.libs", "libhdf5-*")))
    yield from sorted(glob.glob(os.path.join(os.path.dirname(h5py.__file__), ".dylibs", "libhdf5*")))
    found = ctypes.util.find_library("hdf5")
    if found:
        yield found


def _find_attempts_setter() -> Any:
    wanted = tuple(int(v) for v in h5py.version.hdf5_version_tuple[:3])
    for name in _loaded_hdf5_libraries():
        try:
            lib = ctypes.CDLL(name)
            version = [ctypes.c_uint(), ctypes.c_uint(), ctypes.c_uint()]
            lib.H5get_libversion(*(ctypes.byref(v) for v in version))
            setter = lib.H5Pset_metadata_read_attempts
        except (OSError, AttributeError):
            continue
        if tuple(v.value for v in version) != wanted:
            continue
        setter.argtypes = [ctypes.c_int64, ctypes.c_uint]
        setter.restype = ctypes.c_int
        return setter
    return None
