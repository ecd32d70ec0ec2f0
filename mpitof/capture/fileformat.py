"""The values a sweep file's attributes and per-slot datasets take, shared by every writer.

Owns the ``/entry@status`` values, the format version written, the per-frame
metadata datasets and their fill values, the "no device" slot marker, and how
values are put into attributes (ISO 8601 times, JSON text).  The layout itself is
written by :mod:`mpitof.capture.create` and checked by :mod:`mpitof.capture.validate`.
"""

from __future__ import annotations

import datetime as _dt
import json
from typing import Any

import numpy as np

#: Values of the ``/entry@status`` attribute.
STATUS_IN_PROGRESS = "in_progress"
STATUS_COMPLETE = "complete"
STATUS_ABORTED = "aborted"
STATUSES = (STATUS_IN_PROGRESS, STATUS_COMPLETE, STATUS_ABORTED)

#: Format version of the layout mpitof writes (``/entry@file_format``).
FILE_FORMAT_VERSION = 1
#: Its minor version (``/entry@file_format_minor``; absent means 0).  1.1 added
#: ``@buckets``, ``@planned_phase_shift_steps`` and the per-slot phase shift; a
#: file without them is 4 buckets, unshifted.  1.2 added ``@roi``, the readout
#: window of a sweep captured through one (a file without it is the whole sensor),
#: the adaptive sweep (``@mode``, ``/entry/adaptive``) and ``@auto_exposure``.
FILE_FORMAT_MINOR_VERSION = 2

#: Per-frame metadata datasets under ``/entry/sweep``: name -> (dtype, fill value).
FRAME_FIELDS: dict[str, tuple[str, Any]] = {
    "frequency_hz": ("f8", np.nan),
    "integration_time_us": ("f8", np.nan),
    "frame_counter": ("i8", -1),
    "timestamp": ("f8", np.nan),
    "temperature_c": ("f8", np.nan),
    "host_time": ("f8", np.nan),
    "phase_shift_steps": ("i4", -1),
    "phase_shift_rad": ("f8", np.nan),
}
#: The per-frame datasets format 1.1 added, and their value in a 1.0 file's captured slots.
FRAME_FIELDS_1_1: dict[str, Any] = {"phase_shift_steps": 0, "phase_shift_rad": 0.0}
#: Units of the per-frame datasets (``@units``).
FRAME_UNITS = {
    "frequency_hz": "Hz",
    "integration_time_us": "us",
    "timestamp": "s",
    "temperature_c": "degC",
    "host_time": "s",
    "phase_shift_rad": "rad",
}

#: Fill value of ``/entry/sweep/device_index`` for a slot not captured yet.
NO_DEVICE = -1


def now_iso() -> str:
    """The current time as an ISO 8601 string with the UTC offset."""
    return _dt.datetime.now(_dt.timezone.utc).astimezone().isoformat(timespec="milliseconds")


def json_attr(value: Any) -> str:
    """``value`` as JSON text with sorted keys (as ``@config``, ``@device`` and ``@devices`` hold it)."""
    return json.dumps(value, sort_keys=True, default=str)


def attr_text(value: Any) -> Any:
    """An attribute's value with bytes decoded to ``str``."""
    return value.decode() if isinstance(value, bytes) else value

#: ``/entry@mode`` of an adaptive sweep (``docs/file-format.md``, "Adaptive sweeps");
#: a plain sweep has no ``@mode``.
MODE_ADAPTIVE = "adaptive"
#: Bytes of one row of ``/entry/adaptive/stage_log`` (a stage's decision as JSON).
STAGE_LOG_ROW_BYTES = 4096
#: Per-slot datasets of ``/entry/adaptive``: name -> (dtype, fill value).
ADAPTIVE_SLOT_FIELDS: dict[str, tuple[str, Any]] = {
    "capture_order": ("i4", -1),
    "stage": ("i4", -1),
    "skipped": ("u1", 0),
}


def stage_log_rows(n_slots: int) -> int:
    """Rows of the stage log of an adaptive sweep with ``n_slots`` candidates.

    Every stage but the last captures at least one new slot, so a plan has at most
    ``n_slots + 1`` decisions; one row more is spare.
    """
    return int(n_slots) + 2
