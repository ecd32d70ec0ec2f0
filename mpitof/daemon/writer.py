"""Sweep files written by a process that must outlive a full disk.

:class:`~mpitof.capture.store.SweepWriter` closes its HDF5 file when a write fails.
With h5py 3 / HDF5 1.14, closing a file that cannot be extended (ENOSPC, EFBIG)
fails half-way and leaves the library's object table damaged: the next garbage
collection, or any later ``File.close()`` in the same process, crashes it
(segmentation fault).  A one-shot ``mpitof capture`` is about to exit anyway; the
daemon is not.  So the daemon hands :func:`~mpitof.capture.sweep.run_sweep` a
:class:`DaemonSweepWriter`, which after a failed write never touches its HDF5
objects again and keeps them alive (freeing them crashes too).  The file is left
exactly as a killed writer leaves it: every frame flagged ``captured`` is safe and
readable.  Before it is resumed, :func:`detach_file` gives it a new inode, because
HDF5 would hand the damaged handle to any later open of the old one.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mpitof.capture.store import STATUS_ABORTED, SweepWriter, open_sweep_file
from mpitof.capture.sweep import check_plan
from mpitof.errors import MpitofError, StorageError

#: Writers whose HDF5 objects were damaged by a failed write; never freed.
_DAMAGED: list[SweepWriter] = []


def damaged_handles() -> int:
    """How many damaged writers this process keeps (it must then end with
    ``os._exit``: interpreter teardown would free them)."""
    return len(_DAMAGED)


class DaemonSweepWriter(SweepWriter):
    """A :class:`~mpitof.capture.store.SweepWriter` that leaves its HDF5 objects alone
    after a failed write (see the module docstring)."""

    _failed = False

    def write_frame(self, frame: Any) -> None:
        try:
            super().write_frame(frame)
        except StorageError:
            self._failed = True
            _DAMAGED.append(self)
            raise

    def finish(self, status: str) -> None:
        if self._failed:
            raise StorageError(f"{self.path}: left as it is after the failed write; it is resumed once space is free")
        try:
            super().finish(status)
        except StorageError:  # the copy that sets the status failed; the handle closed cleanly
            raise
        except (OSError, RuntimeError) as exc:  # closing the SWMR handle itself failed
            self._failed = True
            _DAMAGED.append(self)
            raise StorageError(f"cannot close {self.path}: {exc}") from None

    def close(self) -> None:
        if not self._failed:
            super().close()


def _source(camera: Any) -> tuple[str, dict[str, Any]]:
    device = dict(camera.device_metadata())
    return ("emulator" if device.get("source") == "emulator" else "hardware"), device


def start_sweep(
    camera: Any, indices: Sequence[int], integration_time_us: float, path: Path, config: dict[str, Any]
) -> DaemonSweepWriter:
    """Check the plan against the board, then create the sweep file.

    Raises
    ------
    SettingError
        If the plan is outside the board's limits (nothing is created).
    StorageError
        If the file exists or cannot be created.
    """
    check_plan(camera, indices, integration_time_us)
    source, device = _source(camera)
    info = camera.info
    writer = DaemonSweepWriter.create(
        path,
        frequency_indices=indices,
        integration_time_us=integration_time_us,
        height=int(info.height),
        width=int(info.width),
        buckets=int(getattr(info, "buckets", 4)),
        source=source,
        device=device,
        config=config,
    )
    assert isinstance(writer, DaemonSweepWriter)
    return writer


def reopen_sweep(camera: Any, path: Path) -> tuple[DaemonSweepWriter, list[int], float]:
    """Reopen an incomplete sweep file for its missing frequencies.

    Returns
    -------
    (writer, missing, integration_time_us)
        ``missing`` may be empty (all frames on disk, the status never set): then
        finish the writer with ``complete``.

    Raises
    ------
    StorageError
        If the file is complete, not a sweep, or was captured from another kind of
        device (emulator or hardware) than ``camera``.
    SettingError
        If its missing frequencies are outside the board's limits.
    """
    with open_sweep_file(path) as h5:
        integration = float(h5["entry"].attrs["planned_integration_time_us"])
        before = str(h5["entry"].attrs.get("source", ""))
    source, _ = _source(camera)
    if source != before:
        raise StorageError(
            f"{path} was captured from {before}, but the device now is {source}; "
            "resume it with the same kind of device"
        )
    writer = DaemonSweepWriter.resume(path)
    assert isinstance(writer, DaemonSweepWriter)
    missing = writer.missing_indices
    if not missing:  # every frame is there; only the final status was never written
        return writer, missing, integration
    try:
        check_plan(camera, missing, integration)
    except MpitofError:
        writer.finish(STATUS_ABORTED)
        raise
    return writer, missing, integration


def detach_file(path: Path) -> None:
    """Give ``path`` a new inode with the same bytes (a copy renamed over it).

    Raises
    ------
    OSError
        If the copy cannot be written (the disk is still full); the file is unchanged.
    """
    tmp = path.with_name(f"{path.name}.tmp-detach-{os.getpid()}")
    try:
        shutil.copyfile(path, tmp)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
