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

Where the parts live
--------------------
This module holds :class:`SweepWriter`.  The layout of a new file and its exclusive
create are in :mod:`mpitof.capture.create`, the rewrite by copy and the stored
decomposition in :mod:`mpitof.capture.rewrite`, what a resume checks and changes in
:mod:`mpitof.capture.resume`, the attribute values in
:mod:`mpitof.capture.fileformat` and the file-system helpers in
:mod:`mpitof.capture.files`; their public names are re-exported here.
"""

from __future__ import annotations

import datetime as _dt
import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from mpitof.capture.create import build_layout, create_file
from mpitof.capture.fileformat import (
    ADAPTIVE_SLOT_FIELDS,
    FILE_FORMAT_VERSION,
    FRAME_FIELDS,
    NO_DEVICE,
    STAGE_LOG_ROW_BYTES,
    STATUS_ABORTED,
    STATUS_COMPLETE,
    STATUS_IN_PROGRESS,
    STATUSES,
    now_iso,
)
from mpitof.capture.files import (
    damaged_handles,
    keep_damaged,
    never_held_a_frame,
    orphan_path,
    replace_synced,
    storage_error,
)
from mpitof.capture.layout import open_sweep_file, read_status
from mpitof.capture.lock import SweepLock
from mpitof.capture.resume import reopen_for_resume
from mpitof.capture.rewrite import (
    clear_unfinished_slots,
    finish_adaptive_plan,
    rewrite_sweep_file,
    write_decomposition,
)
from mpitof.errors import StorageError

#: Names that importers find here; each lives in the module named above.
__all__ = [
    "FILE_FORMAT_VERSION",
    "FRAME_FIELDS",
    "NO_DEVICE",
    "STATUSES",
    "STATUS_ABORTED",
    "STATUS_COMPLETE",
    "STATUS_IN_PROGRESS",
    "SweepWriter",
    "damaged_handles",
    "never_held_a_frame",
    "now_iso",
    "open_sweep_file",
    "orphan_path",
    "read_status",
    "replace_synced",
    "rewrite_sweep_file",
    "write_decomposition",
]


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
        adaptive = h5["entry"].get("adaptive")
        #: Whether the file is an adaptive sweep (``/entry/adaptive``).
        self.adaptive = adaptive is not None
        self._adaptive: dict[str, Any] = {}
        self._next_order = 0
        if adaptive is not None:
            self._adaptive = {name: adaptive[name] for name in (*ADAPTIVE_SLOT_FIELDS, "stage_log", "stage_elapsed_s")}
            order = np.asarray(self._adaptive["capture_order"][...], dtype=np.int64)
            self._next_order = int(order.max()) + 1 if order.size and order.max() >= 0 else 0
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
        phase_shift_steps: int = 0,
        roi: tuple[int, int, int, int] | None = None,
        attributes: dict[str, str] | None = None,
        adaptive_settings: str | None = None,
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
        phase_shift_steps : int
            The phase shift the sweep is planned with, PLL steps (``@planned_phase_shift_steps``).
        roi : (int, int, int, int), optional
            The readout window ``(x0, x1, y0, y1)`` the frames cover (``@roi``);
            its size must be ``width`` x ``height``.  None: the whole sensor.
        source : {"emulator", "hardware"}
            Where the frames come from.
        device, config : dict
            JSON-serialisable descriptions stored as ``/entry@device`` and
            ``/entry@config``.
        compression_level : int
            gzip level 1..9 of the raw stack (with shuffle); 0 stores it
            uncompressed (for benchmarks; files are then 2-3x larger).
        attributes : dict of str to str, optional
            More text attributes of ``/entry``, such as ``auto_exposure`` (JSON).
        adaptive_settings : str, optional
            An adaptive sweep's settings as JSON: the file is then adaptive, with
            one slot per candidate in ``frequency_indices`` and ``/entry/adaptive``
            (write frames with their ``stage``, log each decision with
            :meth:`log_stage`, end with ``finish(..., adaptive_end=...)``).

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
        if roi is not None and (roi[1] - roi[0], roi[3] - roi[2]) != (int(width), int(height)):
            raise ValueError(f"roi {roi} is not {width} x {height} pixels")
        if path.parent.exists() and not os.access(path.parent, os.W_OK):
            raise StorageError(f"cannot create {path}: directory {path.parent} is not writable")
        lock = SweepLock.acquire(path, action="create")
        try:
            h5 = create_file(path, lambda h5: build_layout(
                h5,
                indices=indices,
                integration_time_us=float(integration_time_us),
                shape=(int(buckets), int(height), int(width)),
                source=source,
                device=device,
                config=config,
                compression_level=compression_level,
                phase_shift_steps=int(phase_shift_steps),
                roi=None if roi is None else tuple(int(v) for v in roi),  # type: ignore[arg-type]
                attributes=attributes,
                adaptive_settings=adaptive_settings,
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
            h5, indices, position = reopen_for_resume(path, device=device, allow_other_board=allow_other_board)
            return cls(path, h5, indices, lock, position)
        except BaseException:
            lock.release()
            raise

    # ------------------------------------------------------------------ frames

    @property
    def missing_indices(self) -> list[int]:
        """Planned indices whose frame is not on disk yet, in plan order."""
        return [int(n) for n, done in zip(self.indices, self.captured, strict=False) if not done]

    def write_frame(self, frame: Any, *, stage: int | None = None) -> None:
        """Write one frame into its slot and flush it to disk.

        In an adaptive file the slot's capture order and ``stage`` (the stage that
        captured it) are written and flushed with the header, before ``captured``.

        ``frame`` has ``buckets`` (B, H, W) uint16 and the header attributes
        ``frequency_index``, ``frequency_hz``, ``integration_time_us``,
        ``frame_counter``, ``timestamp_s``, ``temperature_c`` and (0 if it has
        none) ``phase_shift_steps``, ``phase_shift_rad``.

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
            "phase_shift_steps": getattr(frame, "phase_shift_steps", 0),
            "phase_shift_rad": getattr(frame, "phase_shift_rad", 0.0),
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
            if self.adaptive:
                for name, value in (("capture_order", self._next_order), ("stage", -1 if stage is None else stage)):
                    ds = self._adaptive[name]
                    ds[pos] = value
                    ds.flush()
            self._captured[pos] = 1
            self._captured.flush()
        except (OSError, RuntimeError) as exc:  # h5py reports failed flushes as RuntimeError
            done = int(self.captured.sum())
            err = storage_error("write frame n=%d to" % index, self.path, exc)
            self.failure = StorageError(
                f"{err}; the {done} frame(s) written before are safe in the file; "
                f"free space and run: mpitof capture --resume {self.path}"
            )
            self._abandon()
            raise self.failure from None
        self.captured[pos] = True
        self._next_order += 1

    def log_stage(self, row: int, decision: str, elapsed_s: float) -> None:
        """Write an adaptive sweep's decision (its JSON) into row ``row`` of the stage
        log, with the capture time spent when it was made, and flush both.

        Raises
        ------
        StorageError
            On a write error (frames written before stay readable).
        ValueError
            If the file is not adaptive, the row is beyond the log or the text
            longer than a row.
        """
        if self.failure is not None:
            raise self.failure
        if not self.adaptive:
            raise ValueError(f"{self.path} is not an adaptive sweep")
        log, elapsed = self._adaptive["stage_log"], self._adaptive["stage_elapsed_s"]
        data = decision.encode()
        if not 0 <= row < log.shape[0]:
            raise ValueError(f"stage {row} is beyond the stage log's {log.shape[0]} rows")
        if len(data) > STAGE_LOG_ROW_BYTES:
            raise ValueError(f"the decision of stage {row} is {len(data)} bytes, more than {STAGE_LOG_ROW_BYTES}")
        try:
            elapsed[row] = float(elapsed_s)
            elapsed.flush()
            log[row] = data
            log.flush()
        except (OSError, RuntimeError) as exc:
            done = int(self.captured.sum())
            err = storage_error("write stage %d to" % row, self.path, exc)
            self.failure = StorageError(
                f"{err}; the {done} frame(s) written before are safe in the file; "
                f"free space and run: mpitof capture --resume {self.path}"
            )
            self._abandon()
            raise self.failure from None

    # ------------------------------------------------------------------ closing

    def _abandon(self) -> None:
        """After a write error: never touch this file's HDF5 objects again.

        With HDF5 1.14/2.0, closing a file that cannot be extended (ENOSPC, EFBIG)
        fails half-way and leaves the library's object table damaged: a later
        close, or freeing the objects, can crash the process.  So the objects are
        kept alive (:func:`~mpitof.capture.files.keep_damaged`) and the file is
        left exactly as a killed writer leaves it: every frame flagged ``captured``
        is safe and readable, and ``mpitof capture --resume`` finishes it.  A process holding damaged
        handles must end with ``os._exit`` (see :func:`damaged_handles`).

        The file's lock is let go: this writer will never write again, and a
        later resume (the daemon's, after it gave the file a new inode) needs it.
        """
        keep_damaged(self)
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

    def finish(self, status: str, *, adaptive_end: tuple[str, bool] | None = None) -> None:
        """Close the SWMR writer and set ``/entry@status`` and ``@end_time``.

        Parameters
        ----------
        status : {"complete", "aborted", "in_progress"}
            ``complete`` is refused while frames are missing (in an adaptive file,
            unless ``adaptive_end`` says the plan finished).
        adaptive_end : (reason, budget_exhausted), optional
            An adaptive sweep whose plan finished: its uncaptured slots are marked
            ``skipped`` and the reason recorded (``/entry/adaptive@finished_reason``,
            ``@budget_exhausted``, ``@finished``).
        """
        if status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}")
        if adaptive_end is not None and (status != STATUS_COMPLETE or not self.adaptive):
            raise ValueError("adaptive_end goes with status 'complete' in an adaptive file")
        if status == STATUS_COMPLETE and adaptive_end is None and not self.captured.all():
            raise StorageError(
                f"{self.path}: cannot mark complete, frames {self.missing_indices} are missing"
            )
        if self.failure is not None:
            raise self.failure
        unfinished: list[int] = []

        def mark(h5: h5py.File) -> None:
            final = status
            if adaptive_end is not None:
                unfinished[:] = finish_adaptive_plan(h5, *adaptive_end)
                if unfinished:
                    final = STATUS_ABORTED
            elif status == STATUS_COMPLETE:
                unfinished[:] = clear_unfinished_slots(h5)
                if unfinished:
                    final = STATUS_ABORTED
            h5["entry"].attrs["status"] = final
            h5["entry"].attrs["end_time"] = now_iso()

        if not self._path_is_ours():
            self._save_orphan(mark)
        try:
            self._h5.close()
        except (OSError, RuntimeError) as exc:  # flushing the last metadata failed
            self.failure = storage_error("close", self.path, exc)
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
