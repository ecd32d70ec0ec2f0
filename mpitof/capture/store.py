"""Crash-safe HDF5 sweep files (layout in ``docs/file-format.md``).

How nothing gets lost
---------------------
* Every dataset, attribute and NeXus group of a sweep is created first, at its full
  size (one slot per planned frequency), and only then is the file switched to SWMR
  mode.  Nothing new is created while frames arrive, which is what SWMR requires.
* Each frame is written into its slot and flushed, and only then is its
  ``captured`` flag set and flushed.  A ``kill -9`` at any moment leaves a file that
  opens with ``h5py.File(path, "r", swmr=True)`` (and with :func:`open_sweep_file`),
  holding every frame whose flag is set.
* Changes after the capture (status, end time, decomposition) never touch the live
  file: the file is copied object by object into a temporary file beside it, the copy
  is changed, synced, and atomically renamed over the original
  (:func:`rewrite_sweep_file`).  A crash during that step leaves the original intact.
* A file left behind by a killed writer still carries HDF5's "open for write" flags;
  :func:`rewrite_sweep_file` (used by resume) produces a clean file from it.

How two writers are kept apart
------------------------------
* Every writer (a new capture, a resume, a rewrite) holds the file's
  :class:`~mpitof.capture.lock.SweepLock` from before its first change until after
  its last rename; a second writer is refused with the holder's pid and command.
* Before its final rename a writer checks that the path still names the inode it
  wrote.  If another program replaced the file meanwhile, the writer leaves the path
  alone and saves its own frames beside it (``<stem>.orphan-<pid><suffix>``).
* ``complete`` is written only when every slot is flagged captured and has a finite
  read-back frequency; otherwise the file is marked ``aborted`` and the bad slots
  are cleared, so that ``--resume`` captures them again.
* Each slot records which device wrote it (``/entry/sweep/device_index`` into the
  ``/entry@devices`` list), and a resume on another board is refused unless asked
  for.
"""

from __future__ import annotations

import datetime as _dt
import errno
import json
import os
import re
import shutil
import socket
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from mpitof import __version__
from mpitof.capture.layout import open_sweep_file  # noqa: F401  (the reader, re-exported)
from mpitof.capture.lock import SweepLock
from mpitof.errors import OtherBoardError, StorageError

#: Values of the ``/entry@status`` attribute.
STATUS_IN_PROGRESS = "in_progress"
STATUS_COMPLETE = "complete"
STATUS_ABORTED = "aborted"
STATUSES = (STATUS_IN_PROGRESS, STATUS_COMPLETE, STATUS_ABORTED)

#: Format version of the layout written by this module (``/entry@file_format``).
FILE_FORMAT_VERSION = 1

#: Per-frame metadata datasets under ``/entry/sweep``: name -> (dtype, fill value).
FRAME_FIELDS: dict[str, tuple[str, Any]] = {
    "frequency_hz": ("f8", np.nan),
    "integration_time_us": ("f8", np.nan),
    "frame_counter": ("i8", -1),
    "timestamp": ("f8", np.nan),
    "temperature_c": ("f8", np.nan),
    "host_time": ("f8", np.nan),
}


#: Fill value of ``/entry/sweep/device_index`` for a slot not captured yet.
NO_DEVICE = -1

#: HDF5 files whose writer hit a write error; kept alive, never closed (see
#: :meth:`SweepWriter._abandon`).
_DAMAGED: list[Any] = []


def damaged_handles() -> int:
    """How many HDF5 files this process holds after a failed write.

    A process holding any must leave with ``os._exit``: the interpreter's
    clean-up would free them, which can crash inside HDF5.
    """
    return len(_DAMAGED)


def now_iso() -> str:
    """The current time as an ISO 8601 string with the UTC offset."""
    return _dt.datetime.now(_dt.timezone.utc).astimezone().isoformat(timespec="milliseconds")


def _storage_error(action: str, path: Path | str, exc: BaseException) -> StorageError:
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


def _json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, default=str)


def _text(value: Any) -> Any:
    return value.decode() if isinstance(value, bytes) else value


def _identity(path: Path) -> tuple[int, int]:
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


def _devices(entry: h5py.Group) -> list[dict[str, Any]]:
    """``/entry@devices``, or for a file from before it, ``[/entry@device]``."""
    for key, wrap in (("devices", False), ("device", True)):
        raw = entry.attrs.get(key)
        if raw is None:
            continue
        try:
            value = json.loads(_text(raw))
        except (TypeError, ValueError):
            continue
        value = [value] if wrap else value
        if isinstance(value, list):
            return [d for d in value if isinstance(d, dict)]
    return []


def _check_same_board(path: Path, devices: list[dict[str, Any]], device: dict[str, Any]) -> None:
    from mpitof.capture.lock import _printable

    new = str(device.get("serial_number") or "")
    known = [str(d["serial_number"]) for d in devices if d.get("serial_number")]
    if new and known and new not in known:
        raise OtherBoardError(
            f"{path} was captured on board {_printable(known[0], 64)}, but this device is board "
            f"{_printable(new, 64)}: resuming would mix two boards in one file; resume it on board "
            f"{_printable(known[0], 64)}, or pass --force-other-board (each slot records its board)"
        )


def _clear_unfinished_slots(h5: h5py.File) -> list[int]:
    """Clear ``captured`` where a slot has no finite read-back frequency; return the
    indices n of every slot that is not captured (in plan order)."""
    sweep = h5["entry/sweep"]
    captured = np.asarray(sweep["captured"][...], dtype=bool)
    headless = captured & ~np.isfinite(np.asarray(sweep["frequency_hz"][...], dtype=float))
    if headless.any():
        sweep["captured"][...] = (captured & ~headless).astype("u1")
    missing = ~captured | headless
    return [int(n) for n in np.asarray(sweep["frequency_index"][...])[missing]]


def _create_file(path: Path, build: Callable[[h5py.File], None]) -> h5py.File:
    """Create ``path`` exclusively, lay it out with ``build`` and switch it to SWMR.

    The caller holds the file's lock.  On failure the file is removed if it is still
    the one this call created (never anything else).
    """
    if os.path.lexists(path):
        if not never_held_a_frame(path):
            raise StorageError(f"{path} already exists; sweeps are never overwritten")
        path.unlink()  # an empty file that a failed create left: it never held a frame
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o666)
    except FileExistsError:
        raise StorageError(f"{path} already exists; sweeps are never overwritten") from None
    except OSError as exc:
        raise _storage_error("create", path, exc) from None
    try:
        st = os.fstat(fd)
        ours = (st.st_dev, st.st_ino)
    finally:
        os.close(fd)

    def remove_ours() -> None:
        try:
            if _identity(path) == ours:
                path.unlink()
        except OSError:
            pass

    try:
        h5 = h5py.File(path, "w", libver="latest")
    except (OSError, ValueError) as exc:
        remove_ours()
        raise _storage_error("create", path, exc) from None
    try:
        build(h5)
        h5.flush()
        h5.swmr_mode = True
    except BaseException as exc:
        try:
            h5.close()
        except (OSError, RuntimeError):  # a close that failed half-way: never touch it again
            _DAMAGED.append(h5)
        remove_ours()
        if isinstance(exc, (OSError, RuntimeError)):
            raise _storage_error("create", path, exc) from None
        raise
    return h5


class SweepWriter:
    """Writes one sweep file, frame by frame, in SWMR mode.

    Use :meth:`create` for a new sweep or :meth:`resume` to continue one.  Call
    :meth:`write_frame` for each frame as it arrives and :meth:`finish` at the end.

    Parameters are keyword-only; see :meth:`create`.
    """

    def __init__(self, path: Path, h5: h5py.File, indices: np.ndarray, lock: SweepLock, device_index: int = 0):
        self.path = path
        self._h5 = h5
        self._lock = lock
        self.indices = indices
        self._position = {int(n): i for i, n in enumerate(indices)}
        sweep = h5["entry/sweep"]
        self._raw = sweep["raw"]
        self._captured = sweep["captured"]
        self._fields = {name: sweep[name] for name in FRAME_FIELDS}
        self._device_index = sweep["device_index"]
        #: Position of this writer's device in ``/entry@devices``.
        self.device_index = int(device_index)
        self.captured = np.asarray(self._captured[...], dtype=bool)
        st = os.fstat(h5.id.get_vfd_handle())
        self._identity = (st.st_dev, st.st_ino)
        #: The write error that ended this writer, if one did.
        self.failure: StorageError | None = None

    # ------------------------------------------------------------------ creation

    @classmethod
    def create(
        cls,
        path: str | os.PathLike,
        *,
        frequency_indices: Sequence[int],
        integration_time_us: float,
        height: int,
        width: int,
        buckets: int = 4,
        source: str,
        device: dict[str, Any],
        config: dict[str, Any],
        compression_level: int = 4,
    ) -> "SweepWriter":
        """Create a new sweep file and return its writer.

        Parameters
        ----------
        path : path-like
            The new file; it must not exist yet (never overwritten).
        frequency_indices : sequence of int
            The planned indices n, in capture order; one slot each.
        integration_time_us : float
            The planned integration time.
        height, width, buckets : int
            Frame geometry; raw frames are (buckets, height, width) uint16.
        source : {"emulator", "hardware"}
            Where the frames come from.
        device, config : dict
            JSON-serialisable descriptions stored as ``/entry@device`` and
            ``/entry@config``.
        compression_level : int
            gzip level 1..9 of the raw stack (with shuffle); 0 stores it
            uncompressed (for benchmarks; files are then 2-3x larger).

        A file that exists already is refused, except an empty (0-byte) one, which
        never held a frame (a create that failed on a full disk, or was killed, left
        it): it is replaced.  A create that fails removes the file it made, and only
        that file.

        Raises
        ------
        SweepLockedError
            If another writer holds the file's lock.
        StorageError
            If the file exists or cannot be created.
        """
        if source not in ("emulator", "hardware"):
            raise ValueError(f"source must be 'emulator' or 'hardware', not {source!r}")
        path = Path(path)
        indices = np.asarray(list(frequency_indices), dtype=np.int32)
        if indices.ndim != 1 or indices.size == 0:
            raise ValueError("frequency_indices must be a non-empty sequence")
        if path.parent.exists() and not os.access(path.parent, os.W_OK):
            raise StorageError(f"cannot create {path}: directory {path.parent} is not writable")
        lock = SweepLock.acquire(path, action="create")
        try:
            h5 = _create_file(path, lambda h5: _build_layout(
                h5,
                indices=indices,
                integration_time_us=float(integration_time_us),
                shape=(int(buckets), int(height), int(width)),
                source=source,
                device=device,
                config=config,
                compression_level=compression_level,
            ))
            return cls(path, h5, indices, lock, 0)
        except BaseException:
            lock.release()
            raise

    @classmethod
    def resume(
        cls,
        path: str | os.PathLike,
        *,
        device: dict[str, Any] | None = None,
        allow_other_board: bool = False,
    ) -> "SweepWriter":
        """Reopen an incomplete or aborted sweep to capture its missing frames.

        The file's lock is taken first, then the file is rewritten into a clean copy
        (this also clears the flags a killed writer leaves) and reopened in SWMR
        mode.  ``/entry@status`` goes back to ``in_progress``, ``/entry@resumed``
        lists the resume times, and ``device`` is added to ``/entry@devices``.  A
        slot flagged captured without a finite read-back frequency is cleared, so
        that it is captured again.

        Parameters
        ----------
        device : dict, optional
            The device that captures the missing frames (as ``/entry@device``).
        allow_other_board : bool
            Resume even when ``device`` has another serial number than every
            device that wrote into the file.

        Raises
        ------
        SweepLockedError
            If another writer holds the file.
        OtherBoardError
            If ``device`` is another board and ``allow_other_board`` is false.
        StorageError
            If the file is not an mpitof sweep, is already complete, or cannot be
            written.
        """
        path = Path(path)
        lock = SweepLock.acquire(path, action="resume")
        try:
            with open_sweep_file(path, repairable=True) as h5:
                entry = h5["entry"]
                status = str(_text(entry.attrs.get("status", "")))
                devices = _devices(entry)
            if status == STATUS_COMPLETE:
                raise StorageError(f"{path} is already complete; nothing to resume")
            if device is not None and not allow_other_board:
                _check_same_board(path, devices, device)
            if device is None:
                position = 0
            else:
                known = [_json(d) for d in devices]
                position = known.index(_json(device)) if _json(device) in known else len(devices)

            def reopen(h5: h5py.File) -> None:
                entry = h5["entry"]
                entry.attrs["status"] = STATUS_IN_PROGRESS
                previous = [str(t) for t in entry.attrs.get("resumed", [])]
                entry.attrs["resumed"] = np.array(previous + [now_iso()], dtype=h5py.string_dtype())
                entry.attrs["writer_pid"] = os.getpid()
                entry.attrs["writer_host"] = socket.gethostname()
                if device is not None and position == len(devices):
                    entry.attrs["devices"] = _json(devices + [device])
                elif "devices" not in entry.attrs:
                    entry.attrs["devices"] = _json(devices)
                sweep = entry["sweep"]
                captured = np.asarray(sweep["captured"][...], dtype=bool)
                if "device_index" not in sweep:  # a file from before per-slot devices
                    n = captured.size
                    sweep.create_dataset(
                        "device_index", data=np.where(captured, 0, NO_DEVICE).astype("i2"),
                        chunks=(n,), fillvalue=NO_DEVICE,
                    )
                _clear_unfinished_slots(h5)  # a flagged slot without its header is captured again

            rewrite_sweep_file(path, reopen, locked=True)
            try:
                h5 = h5py.File(path, "r+", libver="latest")
                h5.swmr_mode = True
            except OSError as exc:
                raise _storage_error("reopen", path, exc) from None
            indices = np.asarray(h5["entry/sweep/frequency_index"][...], dtype=np.int32)
            return cls(path, h5, indices, lock, position)
        except BaseException:
            lock.release()
            raise

    # ------------------------------------------------------------------ frames

    @property
    def missing_indices(self) -> list[int]:
        """Planned indices whose frame is not on disk yet, in plan order."""
        return [int(n) for n, done in zip(self.indices, self.captured) if not done]

    def write_frame(self, frame: Any) -> None:
        """Write one frame into its slot and flush it to disk.

        ``frame`` has ``buckets`` (B, H, W) uint16 and the header attributes
        ``frequency_index``, ``frequency_hz``, ``integration_time_us``,
        ``frame_counter``, ``timestamp_s`` and ``temperature_c``.

        Raises
        ------
        StorageError
            On a write error (full disk...).  Frames written before stay readable.
        ValueError
            If the frame's index is not in the plan or its shape is wrong.
        """
        if self.failure is not None:
            raise self.failure
        index = int(frame.frequency_index)
        pos = self._position.get(index)
        if pos is None:
            raise ValueError(f"frequency index {index} is not in this sweep's plan")
        buckets = np.asarray(frame.buckets)
        if buckets.shape != self._raw.shape[1:] or buckets.dtype != np.uint16:
            raise ValueError(
                f"frame has shape {buckets.shape} {buckets.dtype}, expected {self._raw.shape[1:]} uint16"
            )
        values = {
            "frequency_hz": frame.frequency_hz,
            "integration_time_us": frame.integration_time_us,
            "frame_counter": frame.frame_counter,
            "timestamp": frame.timestamp_s,
            "temperature_c": frame.temperature_c,
            "host_time": _dt.datetime.now().timestamp(),
        }
        try:
            self._raw[pos] = buckets
            self._raw.flush()
            for name, value in values.items():
                ds = self._fields[name]
                ds[pos] = value
                ds.flush()
            self._device_index[pos] = self.device_index
            self._device_index.flush()
            self._captured[pos] = 1
            self._captured.flush()
        except (OSError, RuntimeError) as exc:  # h5py reports failed flushes as RuntimeError
            done = int(self.captured.sum())
            err = _storage_error("write frame n=%d to" % index, self.path, exc)
            self.failure = StorageError(
                f"{err}; the {done} frame(s) written before are safe in the file; "
                f"free space and run: mpitof capture --resume {self.path}"
            )
            self._abandon()
            raise self.failure from None
        self.captured[pos] = True

    # ------------------------------------------------------------------ closing

    def _abandon(self) -> None:
        """After a write error: never touch this file's HDF5 objects again.

        With HDF5 1.14/2.0, closing a file that cannot be extended (ENOSPC, EFBIG)
        fails half-way and leaves the library's object table damaged: a later
        close, or freeing the objects, can crash the process.  So the objects are
        kept alive in :data:`_DAMAGED` and the file is left exactly as a killed
        writer leaves it: every frame flagged ``captured`` is safe and readable, and
        ``mpitof capture --resume`` finishes it.  A process holding damaged
        handles must end with ``os._exit`` (see :func:`damaged_handles`).

        The file's lock is let go: this writer will never write again, and a
        later resume (the daemon's, after it gave the file a new inode) needs it.
        """
        _DAMAGED.append(self)
        self._lock.release()

    def close(self) -> None:
        """Close the file without changing its status (for error paths), and let go
        of its lock."""
        try:
            if self.failure is None and self._h5.id.valid:
                self._h5.close()
        finally:
            self._lock.release()

    def _path_is_ours(self) -> bool:
        try:
            st = os.stat(self.path)
        except OSError:
            return False
        return (st.st_dev, st.st_ino) == self._identity

    def _save_orphan(self, mark: Callable[[h5py.File], None]) -> None:
        """The path no longer names our file: copy our frames beside it, never over it."""
        done = int(self.captured.sum())
        orphan = orphan_path(self.path)
        try:
            self._h5.flush()
            shutil.copyfile(f"/proc/self/fd/{self._h5.id.get_vfd_handle()}", orphan)
            self._h5.close()
            rewrite_sweep_file(orphan, mark)
        except (OSError, RuntimeError, StorageError) as exc:
            raise StorageError(
                f"{self.path} was replaced by another program while this capture wrote it; "
                f"it was left alone, and saving this capture's {done} frame(s) to {orphan} failed: {exc}"
            ) from None
        finally:
            self._lock.release()
        raise StorageError(
            f"{self.path} was replaced by another program while this capture wrote it; "
            f"it was left alone, and this capture's {done} frame(s) are in {orphan}"
        )

    def finish(self, status: str) -> None:
        """Close the SWMR writer and set ``/entry@status`` and ``@end_time``.

        Parameters
        ----------
        status : {"complete", "aborted", "in_progress"}
            ``complete`` is refused while frames are missing.
        """
        if status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}")
        if status == STATUS_COMPLETE and not self.captured.all():
            raise StorageError(
                f"{self.path}: cannot mark complete, frames {self.missing_indices} are missing"
            )
        if self.failure is not None:
            raise self.failure
        unfinished: list[int] = []

        def mark(h5: h5py.File) -> None:
            final = status
            if status == STATUS_COMPLETE:
                unfinished[:] = _clear_unfinished_slots(h5)
                if unfinished:
                    final = STATUS_ABORTED
            h5["entry"].attrs["status"] = final
            h5["entry"].attrs["end_time"] = now_iso()

        if not self._path_is_ours():
            self._save_orphan(mark)
        try:
            self._h5.close()
        except (OSError, RuntimeError) as exc:  # flushing the last metadata failed
            self.failure = _storage_error("close", self.path, exc)
            self._abandon()
            raise self.failure from None
        try:
            rewrite_sweep_file(self.path, mark, locked=True, expect=self._identity)
        finally:
            self._lock.release()
        if unfinished:
            raise StorageError(
                f"{self.path}: cannot mark complete, frames n={', '.join(map(str, unfinished))} are "
                f"missing or have no read-back frequency; marked aborted: run mpitof capture --resume {self.path}"
            )

    def __enter__(self) -> "SweepWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _build_layout(
    h5: h5py.File,
    *,
    indices: np.ndarray,
    integration_time_us: float,
    shape: tuple[int, int, int],
    source: str,
    device: dict[str, Any],
    config: dict[str, Any],
    compression_level: int,
) -> None:
    n_freq = int(indices.size)
    h5.attrs["NX_class"] = "NXroot"
    h5.attrs["default"] = "entry"
    h5.attrs["creator"] = f"mpitof {__version__}"
    h5.attrs["file_time"] = now_iso()

    entry = h5.create_group("entry")
    entry.attrs["NX_class"] = "NXentry"
    entry.attrs["default"] = "raw_frames"
    entry.attrs["status"] = STATUS_IN_PROGRESS
    entry.attrs["source"] = source
    entry.attrs["mpitof_version"] = __version__
    entry.attrs["file_format"] = FILE_FORMAT_VERSION
    entry.attrs["config"] = _json(config)
    entry.attrs["device"] = _json(device)
    entry.attrs["devices"] = _json([device])
    entry.attrs["start_time"] = now_iso()
    entry.attrs["end_time"] = ""
    entry.attrs["planned_integration_time_us"] = integration_time_us
    entry.attrs["writer_pid"] = os.getpid()
    entry.attrs["writer_host"] = socket.gethostname()
    entry.attrs["resumed"] = np.array([], dtype=h5py.string_dtype())

    sweep = entry.create_group("sweep")
    sweep.attrs["NX_class"] = "NXcollection"
    raw = sweep.create_dataset(
        "raw",
        shape=(n_freq, *shape),
        dtype="u2",
        chunks=(1, *shape),
        compression="gzip" if compression_level else None,
        compression_opts=compression_level or None,
        shuffle=bool(compression_level),
        fillvalue=0,
    )
    raw.attrs["units"] = "counts"
    raw.attrs["long_name"] = "raw 4-bucket ADC counts (frequency, bucket, y, x)"
    # Small per-frame datasets are chunked too: contiguous storage is allocated late,
    # which a SWMR writer must not do after the switch.
    fi = sweep.create_dataset("frequency_index", data=indices, chunks=(n_freq,))
    fi.attrs["long_name"] = "frequency index n (f = n * f0)"
    sweep.create_dataset("captured", shape=(n_freq,), dtype="u1", fillvalue=0, chunks=(n_freq,))
    di = sweep.create_dataset("device_index", shape=(n_freq,), dtype="i2", fillvalue=NO_DEVICE, chunks=(n_freq,))
    di.attrs["long_name"] = "position in /entry@devices of the device that captured the slot (-1: not captured)"
    for name, (dtype, fill) in FRAME_FIELDS.items():
        ds = sweep.create_dataset(name, shape=(n_freq,), dtype=dtype, fillvalue=fill, chunks=(n_freq,))
        ds.attrs["units"] = {
            "frequency_hz": "Hz",
            "integration_time_us": "us",
            "timestamp": "s",
            "temperature_c": "degC",
            "host_time": "s",
        }.get(name, "")
    for axis, size in (("bucket", shape[0]), ("y", shape[1]), ("x", shape[2])):
        sweep.create_dataset(axis, data=np.arange(size, dtype=np.int32))

    # NeXus view of the raw frames, so that silx view / h5web show a picture.
    frames = entry.create_group("raw_frames")
    frames.attrs["NX_class"] = "NXdata"
    frames.attrs["signal"] = "raw"
    frames.attrs["axes"] = ["frequency_index", "bucket", "y", "x"]
    for name in ("raw", "frequency_index", "bucket", "y", "x"):
        frames[name] = sweep[name]


# ---------------------------------------------------------------------- reading


def read_status(path: str | os.PathLike) -> str:
    """Return ``/entry@status`` of a sweep file."""
    with open_sweep_file(path) as h5:
        return str(h5["entry"].attrs.get("status", ""))


def _copy_attrs(src: h5py.AttributeManager, dst: h5py.AttributeManager) -> None:
    for key, value in src.items():
        dst[key] = value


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


def rewrite_sweep_file(
    path: str | os.PathLike,
    change: Callable[[h5py.File], None],
    *,
    locked: bool = False,
    expect: tuple[int, int] | None = None,
) -> None:
    """Apply ``change`` to a sweep file without ever putting the original at risk.

    The file is copied object by object (HDF5 object copy: compressed chunks are
    copied as they are) into ``<name>.tmp-<pid>`` beside it, ``change(h5)`` is called
    on the copy opened read-write, the copy is fsynced, and it replaces the original
    by an atomic rename.  Works on files left by a killed SWMR writer, and the
    result is a clean, normally closed file.

    The file's :class:`~mpitof.capture.lock.SweepLock` is held throughout (taken
    here unless ``locked`` says the caller holds it), and the rename happens only if
    the path still names the inode that was copied; otherwise the changed copy is
    kept as ``<stem>.orphan-<pid><suffix>`` and the path left alone.

    Parameters
    ----------
    locked : bool
        The caller holds the file's lock already.
    expect : (st_dev, st_ino), optional
        The inode the caller wrote; refuse if the path names another one.

    Raises
    ------
    SweepLockedError
        If another writer holds the file (and ``locked`` is false).
    StorageError
        If reading the original or writing the copy fails (the original is left
        untouched and the temporary file removed), or if the path was replaced
        meanwhile by another program.
    """
    path = Path(path)
    lock = None if locked else SweepLock.acquire(path, action="update")
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    try:
        source = _identity(path)
        if expect is not None and source != expect:
            raise StorageError(f"{path} was replaced by another program; it was left alone")
        with open_sweep_file(path, repairable=True) as src, h5py.File(tmp, "w", libver="latest") as dst:
            _copy_attrs(src.attrs, dst.attrs)
            for name in src:
                # One copy call per top-level group keeps hard links inside it
                # (the NXdata views) pointing at one shared copy.
                src.copy(src[name], dst, name=name)
            change(dst)
        try:
            now = _identity(path)
        except FileNotFoundError:
            now = None
        if now != source:
            orphan = orphan_path(path)
            os.replace(tmp, orphan)
            raise StorageError(
                f"{path} was replaced by another program during this update; it was left alone, "
                f"and the updated copy is {orphan}"
            )
        replace_synced(tmp, path)
    except (OSError, RuntimeError) as exc:
        tmp.unlink(missing_ok=True)
        raise _storage_error("update", path, exc) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        if lock is not None:
            lock.release()



def write_decomposition(
    path: str | os.PathLike,
    arrays: dict[str, np.ndarray],
    attrs: dict[str, Any],
) -> None:
    """Store a decomposition as ``/entry/decomposition`` (replacing any earlier one).

    Parameters
    ----------
    path : path-like
        A sweep file.  It is changed through :func:`rewrite_sweep_file`, so a crash
        meanwhile leaves the original intact.
    arrays : dict
        ``depth`` and ``amplitude`` (K, H, W), ``count`` (H, W) and optionally
        ``depth_std`` (K, H, W) and ``residual`` (H, W).
    attrs : dict
        Scalars describing the run (method, max_components, noise_sigma,
        calibration, solve_time_s...), stored as attributes of the group.
    """
    dtypes = {"count": "u1"}

    def add(h5: h5py.File) -> None:
        entry = h5["entry"]
        if "decomposition" in entry:
            del entry["decomposition"]
        group = entry.create_group("decomposition")
        group.attrs["NX_class"] = "NXdata"
        group.attrs["signal"] = "depth"
        group.attrs["auxiliary_signals"] = [n for n in ("amplitude", "depth_std") if n in arrays]
        group.attrs["axes"] = ["component", "y", "x"]
        k = int(np.asarray(arrays["depth"]).shape[0])
        group.create_dataset("component", data=np.arange(k, dtype=np.int32))
        group["y"] = entry["sweep/y"]
        group["x"] = entry["sweep/x"]
        units = {"depth": "m", "depth_std": "m", "amplitude": "counts", "residual": "counts^2"}
        for name, value in arrays.items():
            data = np.asarray(value, dtype=dtypes.get(name, "f4"))
            ds = group.create_dataset(name, data=data, compression="gzip", shuffle=True)
            if name in units:
                ds.attrs["units"] = units[name]
        for key, value in attrs.items():
            group.attrs[key] = "" if value is None else value
        group.attrs["solved_time"] = now_iso()
        entry.attrs["default"] = "decomposition"

    rewrite_sweep_file(path, add)
