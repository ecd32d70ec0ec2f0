"""Making an interrupted sweep file ready for more frames.

Owns the checks and changes a resume makes before its writer writes again: which
devices wrote the file (``/entry@devices``), the refusal to mix two boards, the
clean rewrite that also clears the flags a killed writer leaves, and the reopening
in SWMR mode (:func:`reopen_for_resume`).  The caller holds the file's lock.
"""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from mpitof.capture.fileformat import (
    FRAME_FIELDS,
    FRAME_FIELDS_1_1,
    FRAME_UNITS,
    NO_DEVICE,
    STATUS_COMPLETE,
    STATUS_IN_PROGRESS,
    attr_text,
    json_attr,
    now_iso,
)
from mpitof.capture.files import storage_error
from mpitof.capture.layout import open_sweep_file
from mpitof.capture.lock import _printable
from mpitof.capture.rewrite import clear_unfinished_slots, rewrite_sweep_file
from mpitof.errors import OtherBoardError, StorageError


def _devices(entry: h5py.Group) -> list[dict[str, Any]]:
    """``/entry@devices``, or for a file from before it, ``[/entry@device]``."""
    for key, wrap in (("devices", False), ("device", True)):
        raw = entry.attrs.get(key)
        if raw is None:
            continue
        try:
            value = json.loads(attr_text(raw))
        except (TypeError, ValueError):
            continue
        value = [value] if wrap else value
        if isinstance(value, list):
            return [d for d in value if isinstance(d, dict)]
    return []


def _check_same_board(path: Path, devices: list[dict[str, Any]], device: dict[str, Any]) -> None:
    new = str(device.get("serial_number") or "")
    known = [str(d["serial_number"]) for d in devices if d.get("serial_number")]
    if new and known and new not in known:
        raise OtherBoardError(
            f"{path} was captured on board {_printable(known[0], 64)}, but this device is board "
            f"{_printable(new, 64)}: resuming would mix two boards in one file; resume it on board "
            f"{_printable(known[0], 64)}, or pass --force-other-board (each slot records its board)"
        )


def reopen_for_resume(
    path: Path, *, device: dict[str, Any] | None, allow_other_board: bool
) -> tuple[h5py.File, np.ndarray, int]:
    """Rewrite an incomplete or aborted sweep file for a resume and reopen it for writing.

    ``/entry@status`` goes back to ``in_progress``, the resume time is added to
    ``/entry@resumed``, ``device`` to ``/entry@devices``, and a slot flagged
    captured without a finite read-back frequency is cleared.  The caller holds the
    file's lock.

    Returns
    -------
    (h5, indices, position)
        The file open read-write in SWMR mode, its planned indices n (F,) int32,
        and the position of ``device`` in ``/entry@devices`` (0 without one).

    Raises
    ------
    OtherBoardError
        If ``device`` is another board and ``allow_other_board`` is false.
    StorageError
        If the file is not an mpitof sweep, is already complete, or cannot be
        written.
    """
    with open_sweep_file(path, repairable=True) as h5:
        entry = h5["entry"]
        status = str(attr_text(entry.attrs.get("status", "")))
        devices = _devices(entry)
    if status == STATUS_COMPLETE:
        raise StorageError(f"{path} is already complete; nothing to resume")
    if device is not None and not allow_other_board:
        _check_same_board(path, devices, device)
    if device is None:
        position = 0
    else:
        known = [json_attr(d) for d in devices]
        position = known.index(json_attr(device)) if json_attr(device) in known else len(devices)

    def reopen(h5: h5py.File) -> None:
        entry = h5["entry"]
        entry.attrs["status"] = STATUS_IN_PROGRESS
        previous = [str(t) for t in entry.attrs.get("resumed", [])]
        entry.attrs["resumed"] = np.array(previous + [now_iso()], dtype=h5py.string_dtype())
        entry.attrs["writer_pid"] = os.getpid()
        entry.attrs["writer_host"] = socket.gethostname()
        if device is not None and position == len(devices):
            entry.attrs["devices"] = json_attr(devices + [device])
        elif "devices" not in entry.attrs:
            entry.attrs["devices"] = json_attr(devices)
        sweep = entry["sweep"]
        captured = np.asarray(sweep["captured"][...], dtype=bool)
        if "device_index" not in sweep:  # a file from before per-slot devices
            n = captured.size
            sweep.create_dataset(
                "device_index", data=np.where(captured, 0, NO_DEVICE).astype("i2"),
                chunks=(n,), fillvalue=NO_DEVICE,
            )
        for name, old in FRAME_FIELDS_1_1.items():  # a format 1.0 file: 4 buckets, unshifted
            if name not in sweep:
                dtype, fill = FRAME_FIELDS[name]
                ds = sweep.create_dataset(
                    name, data=np.where(captured, old, fill).astype(dtype), chunks=(captured.size,), fillvalue=fill
                )
                ds.attrs["units"] = FRAME_UNITS.get(name, "")
        clear_unfinished_slots(h5)  # a flagged slot without its header is captured again

    rewrite_sweep_file(path, reopen, locked=True)
    try:
        h5 = h5py.File(path, "r+", libver="latest")
        h5.swmr_mode = True
    except OSError as exc:
        raise storage_error("reopen", path, exc) from None
    indices = np.asarray(h5["entry/sweep/frequency_index"][...], dtype=np.int32)
    return h5, indices, position
