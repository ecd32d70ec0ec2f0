"""Creating a new sweep file: its whole layout first, then the switch to SWMR.

Owns :func:`build_layout`, which creates every group, dataset and attribute of a
sweep at its full size (one slot per planned frequency, and the NeXus views), and
:func:`create_file`, which creates the file exclusively, lays it out and switches
it to SWMR mode, removing only the file it made when that fails.  Nothing is
created afterwards, as SWMR requires.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from mpitof import __version__
from mpitof.capture.fileformat import (
    ADAPTIVE_SLOT_FIELDS,
    FILE_FORMAT_MINOR_VERSION,
    FILE_FORMAT_VERSION,
    FRAME_FIELDS,
    FRAME_UNITS,
    MODE_ADAPTIVE,
    NO_DEVICE,
    STAGE_LOG_ROW_BYTES,
    STATUS_IN_PROGRESS,
    json_attr,
    now_iso,
    stage_log_rows,
)
from mpitof.capture.files import file_identity, keep_damaged, never_held_a_frame, storage_error
from mpitof.errors import StorageError


def create_file(path: Path, build: Callable[[h5py.File], None]) -> h5py.File:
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
        raise storage_error("create", path, exc) from None
    try:
        st = os.fstat(fd)
        ours = (st.st_dev, st.st_ino)
    finally:
        os.close(fd)

    def remove_ours() -> None:
        try:
            if file_identity(path) == ours:
                path.unlink()
        except OSError:
            pass

    try:
        h5 = h5py.File(path, "w", libver="latest")
    except (OSError, ValueError) as exc:
        remove_ours()
        raise storage_error("create", path, exc) from None
    try:
        build(h5)
        h5.flush()
        h5.swmr_mode = True
    except BaseException as exc:
        try:
            h5.close()
        except (OSError, RuntimeError):  # a close that failed half-way: never touch it again
            keep_damaged(h5)
        remove_ours()
        if isinstance(exc, (OSError, RuntimeError)):
            raise storage_error("create", path, exc) from None
        raise
    return h5


def build_layout(
    h5: h5py.File,
    *,
    indices: np.ndarray,
    integration_time_us: float,
    shape: tuple[int, int, int],
    source: str,
    device: dict[str, Any],
    config: dict[str, Any],
    compression_level: int,
    phase_shift_steps: int = 0,
    roi: tuple[int, int, int, int] | None = None,
    attributes: dict[str, str] | None = None,
    adaptive_settings: str | None = None,
) -> None:
    """Create every group, dataset and attribute of a new sweep in ``h5``, at full size.

    ``shape`` is (buckets, height, width) of one frame; ``phase_shift_steps`` the
    shift the sweep was planned with (each slot records its own); ``roi`` the
    readout window ``(x0, x1, y0, y1)`` the frames cover (``/entry@roi``, and the
    ``x`` and ``y`` axes in sensor pixels), None for the whole sensor.  ``attributes``
    are more text attributes of ``/entry`` (e.g. ``auto_exposure``, JSON), written
    before the file is in SWMR mode.  With
    ``adaptive_settings`` (the settings as JSON) the sweep is adaptive: one slot per
    candidate, ``/entry@mode = "adaptive"`` and the ``/entry/adaptive`` group
    (:func:`build_adaptive_layout`).
    """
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
    entry.attrs["file_format_minor"] = FILE_FORMAT_MINOR_VERSION
    entry.attrs["buckets"] = int(shape[0])
    entry.attrs["planned_phase_shift_steps"] = int(phase_shift_steps)
    if roi is not None:
        entry.attrs["roi"] = np.asarray(roi, dtype=np.int32)
    entry.attrs["config"] = json_attr(config)
    entry.attrs["device"] = json_attr(device)
    entry.attrs["devices"] = json_attr([device])
    entry.attrs["start_time"] = now_iso()
    entry.attrs["end_time"] = ""
    entry.attrs["planned_integration_time_us"] = integration_time_us
    entry.attrs["writer_pid"] = os.getpid()
    entry.attrs["writer_host"] = socket.gethostname()
    entry.attrs["resumed"] = np.array([], dtype=h5py.string_dtype())
    for key, value in (attributes or {}).items():
        entry.attrs[key] = value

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
    raw.attrs["long_name"] = f"raw {shape[0]}-bucket ADC counts (frequency, bucket, y, x)"
    # Small per-frame datasets are chunked too: contiguous storage is allocated late,
    # which a SWMR writer must not do after the switch.
    fi = sweep.create_dataset("frequency_index", data=indices, chunks=(n_freq,))
    fi.attrs["long_name"] = "frequency index n (f = n * f0)"
    sweep.create_dataset("captured", shape=(n_freq,), dtype="u1", fillvalue=0, chunks=(n_freq,))
    di = sweep.create_dataset("device_index", shape=(n_freq,), dtype="i2", fillvalue=NO_DEVICE, chunks=(n_freq,))
    di.attrs["long_name"] = "position in /entry@devices of the device that captured the slot (-1: not captured)"
    for name, (dtype, fill) in FRAME_FIELDS.items():
        ds = sweep.create_dataset(name, shape=(n_freq,), dtype=dtype, fillvalue=fill, chunks=(n_freq,))
        ds.attrs["units"] = FRAME_UNITS.get(name, "")
    x0, y0 = (0, 0) if roi is None else (int(roi[0]), int(roi[2]))
    for axis, start, size in (("bucket", 0, shape[0]), ("y", y0, shape[1]), ("x", x0, shape[2])):
        sweep.create_dataset(axis, data=np.arange(start, start + size, dtype=np.int32))

    # NeXus view of the raw frames, so that silx view / h5web show a picture.
    frames = entry.create_group("raw_frames")
    frames.attrs["NX_class"] = "NXdata"
    frames.attrs["signal"] = "raw"
    frames.attrs["axes"] = ["frequency_index", "bucket", "y", "x"]
    for name in ("raw", "frequency_index", "bucket", "y", "x"):
        frames[name] = sweep[name]
    if adaptive_settings is not None:
        entry.attrs["mode"] = MODE_ADAPTIVE
        build_adaptive_layout(entry, n_freq, adaptive_settings)


def build_adaptive_layout(entry: h5py.Group, n_slots: int, settings: str) -> None:
    """Create ``/entry/adaptive`` at full size: the per-slot capture order, stage and
    skipped flag, and the stage log (one fixed-length row per possible decision).

    What is only known at the end (``@finished``, ``@finished_reason``,
    ``@budget_exhausted``, ``skipped``) is set when the writer finishes the file,
    on a copy (:mod:`mpitof.capture.rewrite`).
    """
    group = entry.create_group("adaptive")
    group.attrs["NX_class"] = "NXcollection"
    group.attrs["settings"] = settings
    group.attrs["finished"] = False
    group.attrs["finished_reason"] = ""
    group.attrs["budget_exhausted"] = False
    long_names = {
        "capture_order": "position of the slot in capture order, 0 first (-1: not captured)",
        "stage": "stage that captured the slot, 0 first (-1: not captured)",
        "skipped": "1 where the finished plan never captured the slot (skipped on purpose)",
    }
    for name, (dtype, fill) in ADAPTIVE_SLOT_FIELDS.items():
        ds = group.create_dataset(name, shape=(n_slots,), dtype=dtype, fillvalue=fill, chunks=(n_slots,))
        ds.attrs["long_name"] = long_names[name]
    rows = stage_log_rows(n_slots)
    # One uncompressed chunk per row: a decision's write touches only its own row,
    # and rows not used take no space.
    log = group.create_dataset(
        "stage_log", shape=(rows,), dtype=f"S{STAGE_LOG_ROW_BYTES}", fillvalue=b"", chunks=(1,),
    )
    log.attrs["long_name"] = "each stage's decision as JSON (StageDecision), in order; empty rows unused"
    elapsed = group.create_dataset("stage_elapsed_s", shape=(rows,), dtype="f8", fillvalue=np.nan, chunks=(rows,))
    elapsed.attrs["units"] = "s"
    elapsed.attrs["long_name"] = "capture time spent when the stage was decided (NaN: unused row)"
