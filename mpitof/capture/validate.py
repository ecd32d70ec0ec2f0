"""The rules a sweep file must follow to be read (``docs/file-format.md``, "Validation").

Owns :func:`check_layout` and what it checks against: the datasets and their types,
lengths that agree, sizes within the sensor and the frequency plan, the known
``@file_format`` and ``@status`` values, the optional per-slot device record and
decomposition, and links (no soft links on the paths a reader follows, no external
links anywhere).  Nothing large is read: only the per-slot vectors and attributes.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from mpitof.capture.fileformat import ADAPTIVE_SLOT_FIELDS, MODE_ADAPTIVE, stage_log_rows
from mpitof.capture.swmr import hdf5_reason
from mpitof.constants import MAX_FREQUENCY_INDEX, SENSOR_HEIGHT, SENSOR_WIDTH
from mpitof.errors import DamagedSweepFile, InvalidSweepFile

#: ``/entry@file_format`` values this version reads (any minor version: minor
#: versions only add).
KNOWN_FILE_FORMATS = (1,)
#: Bucket counts a raw frame may have (what the board samples).
KNOWN_BUCKET_COUNTS = (4, 8)
#: Values of ``/entry@status``.
KNOWN_STATUSES = ("in_progress", "complete", "aborted")
#: Most links looked at when checking a file for external links.
MAX_LINKS = 10_000
#: Most paths per pixel a stored decomposition may hold.
MAX_COMPONENTS = MAX_FREQUENCY_INDEX

#: Per-slot vectors under ``/entry/sweep``: name -> dtype kinds accepted.
SLOT_VECTORS: dict[str, str] = {
    "frequency_index": "iu",
    "captured": "iub",
    "frequency_hz": "f",
    "integration_time_us": "f",
    "frame_counter": "iu",
    "timestamp": "f",
    "temperature_c": "f",
    "host_time": "f",
}
#: Per-slot vectors that format 1.1 added (optional: a 1.0 file has none).
OPTIONAL_SLOT_VECTORS: dict[str, str] = {"phase_shift_steps": "iu", "phase_shift_rad": "f"}
#: Datasets of ``/entry/decomposition``: name -> (rank: 3 = (K, H, W), 2 = (H, W),
#: dtype kinds, required).
DECOMPOSITION_ARRAYS: dict[str, tuple[int, str, bool]] = {
    "depth": (3, "f", True),
    "amplitude": (3, "f", True),
    "depth_std": (3, "f", False),
    "count": (2, "iu", True),
    "residual": (2, "f", False),
    "misfit": (2, "iub", False),
}


def _invalid(path: Path, what: str) -> InvalidSweepFile:
    return InvalidSweepFile(f"not a valid sweep file: {path}: {what}")


def _member(group: h5py.Group, name: str, path: Path, *, required: bool = True) -> Any:
    """``group[name]`` reached by a hard link, else an error (or None if absent and
    not required)."""
    where = f"{group.name.rstrip('/')}/{name}"
    try:
        link = group.get(name, getlink=True)
    except (KeyError, RuntimeError, OSError, ValueError):
        link = None
    if link is None:
        if required:
            raise _invalid(path, f"{where} is missing")
        return None
    if isinstance(link, h5py.ExternalLink):
        raise _invalid(path, f"{where} is an external link to {link.filename}; a sweep file is self-contained")
    if isinstance(link, h5py.SoftLink):
        raise _invalid(path, f"{where} is a soft link to {link.path}; the layout has none")
    try:
        return group[name]
    except (KeyError, RuntimeError, ValueError) as exc:  # the link is there, its object is not readable
        raise DamagedSweepFile(f"truncated or damaged file: {path}: cannot open {where} ({hdf5_reason(exc)})") from None


def _dataset(group: h5py.Group, name: str, path: Path, *, required: bool = True) -> h5py.Dataset | None:
    obj = _member(group, name, path, required=required)
    if obj is not None and not isinstance(obj, h5py.Dataset):
        raise _invalid(path, f"{obj.name} is a group, not a dataset")
    return obj


def _group(group: h5py.Group, name: str, path: Path, *, required: bool = True) -> h5py.Group | None:
    obj = _member(group, name, path, required=required)
    if obj is not None and not isinstance(obj, h5py.Group):
        raise _invalid(path, f"{obj.name} is a dataset, not a group")
    return obj


def _kind(ds: h5py.Dataset) -> str:
    return ds.dtype.kind if ds.dtype.fields is None else "V"


def _check_filters(ds: h5py.Dataset, path: Path) -> None:
    plist = ds.id.get_create_plist()
    for i in range(plist.get_nfilters()):
        code, _flags, _values, name = plist.get_filter(i)
        if not h5py.h5z.filter_avail(code):
            label = name.decode(errors="replace") if isinstance(name, bytes) else str(name)
            raise _invalid(
                path, f"{ds.name} needs HDF5 filter {code} ({label}), which this HDF5 lacks"
            )


def _text_attr(attrs: h5py.AttributeManager, name: str, where: str, path: Path, *, required: bool) -> str | None:
    if name not in attrs:
        if required:
            raise _invalid(path, f"{where}@{name} is missing")
        return None
    value = attrs[name]
    if isinstance(value, bytes):
        value = value.decode(errors="replace")
    if isinstance(value, np.ndarray) and value.shape == () and value.dtype.kind in "OSU":
        value = value.item()
        value = value.decode(errors="replace") if isinstance(value, bytes) else value
    if not isinstance(value, str):
        raise _invalid(path, f"{where}@{name} is not a string")
    return value


def _number_attr(attrs: h5py.AttributeManager, name: str, where: str, path: Path) -> float:
    if name not in attrs:
        raise _invalid(path, f"{where}@{name} is missing")
    value = np.asarray(attrs[name])
    if value.shape != () or value.dtype.kind not in "iuf":
        raise _invalid(path, f"{where}@{name} is not a number")
    return float(value)


def check_layout(h5: h5py.File, path: Path, *, repairable: bool = False) -> None:
    """Check that an open file has the sweep layout of ``docs/file-format.md``.

    Parameters
    ----------
    h5 : h5py.File
        The open file.
    path : Path
        Its path, for the messages.
    repairable : bool
        Let captured slots without a finite read-back frequency through (see
        :func:`open_sweep_file`).

    Raises
    ------
    InvalidSweepFile
        Naming the first rule the file breaks.
    OSError, RuntimeError
        If HDF5 cannot read an object (a damaged file; :func:`open_sweep_file`
        turns these into :class:`~mpitof.errors.DamagedSweepFile`).
    """
    if h5.get("entry", getlink=True) is None:
        raise _invalid(path, "no /entry (not an mpitof sweep file)")
    entry = _group(h5, "entry", path)
    if entry.get("sweep", getlink=True) is None:
        raise _invalid(path, "no /entry/sweep (not an mpitof sweep file)")
    sweep = _group(entry, "sweep", path)
    _check_entry_attrs(entry, path)
    raw = _dataset(sweep, "raw", path)
    n_slots, height, width = _check_raw(raw, path)
    if "buckets" in entry.attrs and _number_attr(entry.attrs, "buckets", "/entry", path) != raw.shape[1]:
        raise _invalid(path, f"/entry@buckets is {_shown(entry.attrs['buckets'])}, but raw has {raw.shape[1]}")
    if "roi" in entry.attrs:
        _check_roi(entry.attrs["roi"], path, height, width)
    vectors = {name: _dataset(sweep, name, path) for name in SLOT_VECTORS}
    for name in OPTIONAL_SLOT_VECTORS:
        if sweep.get(name, getlink=True) is not None:
            vectors[name] = _dataset(sweep, name, path)
    kinds = {**SLOT_VECTORS, **OPTIONAL_SLOT_VECTORS}
    for name, ds in vectors.items():
        if _kind(ds) not in kinds[name]:
            raise _invalid(path, f"{ds.name} has type {ds.dtype}, not {_kinds_text(kinds[name])}")
        if ds.shape != (n_slots,):
            raise _invalid(path, f"{ds.name} has shape {ds.shape}, but raw has {n_slots} slots")
        _check_filters(ds, path)
    indices = np.asarray(vectors["frequency_index"][...])
    if indices.min() < 1 or indices.max() > MAX_FREQUENCY_INDEX:
        bad = int(indices[(indices < 1) | (indices > MAX_FREQUENCY_INDEX)][0])
        raise _invalid(path, f"frequency index {bad} is outside 1..{MAX_FREQUENCY_INDEX}")
    if np.unique(indices).size != indices.size:
        raise _invalid(path, "/entry/sweep/frequency_index repeats an index")
    captured = np.asarray(vectors["captured"][...])
    if not np.isin(captured, (0, 1)).all():
        raise _invalid(path, "/entry/sweep/captured holds values other than 0 and 1")
    frequency = np.asarray(vectors["frequency_hz"][...], dtype=np.float64)
    with np.errstate(invalid="ignore"):
        bad = np.flatnonzero(captured.astype(bool) & ~(np.isfinite(frequency) & (frequency > 0)))
    if bad.size and not repairable:
        slot = int(bad[0])
        raise _invalid(
            path,
            f"captured slot {slot} (n={int(indices[slot])}) has frequency_hz {frequency[slot]}; "
            f"mpitof capture --resume {path} captures it again",
        )
    _check_device_index(sweep, entry, path, n_slots)
    _check_adaptive(entry, path, n_slots)
    if entry.get("decomposition", getlink=True) is not None:
        n_frames = int(captured.astype(bool).sum())
        _check_decomposition(_group(entry, "decomposition", path), path, n_slots, height, width, n_frames)
    _check_links(h5, path)


def _check_roi(value: Any, path: Path, height: int, width: int) -> None:
    """``/entry@roi``: four integers x0 < x1, y0 < y1 within the sensor, the size of raw's frames."""
    roi = np.asarray(value)
    if roi.shape != (4,) or roi.dtype.kind not in "iu":
        raise _invalid(path, f"/entry@roi is {_shown(value)}, not 4 integers (x0, x1, y0, y1)")
    x0, x1, y0, y1 = (int(v) for v in roi)
    if not (0 <= x0 < x1 <= SENSOR_WIDTH and 0 <= y0 < y1 <= SENSOR_HEIGHT):
        raise _invalid(
            path, f"/entry@roi {x0}:{x1},{y0}:{y1} is not a window of the {SENSOR_WIDTH}x{SENSOR_HEIGHT} sensor"
        )
    if (x1 - x0, y1 - y0) != (width, height):
        raise _invalid(path, f"/entry@roi {x0}:{x1},{y0}:{y1} is {x1 - x0}x{y1 - y0} pixels, but raw's frames "
                       f"are {width}x{height}")


def _check_device_index(sweep: h5py.Group, entry: h5py.Group, path: Path, n_slots: int) -> None:
    """The optional per-slot board record: ``device_index`` (F,) integers, -1 or a
    position in the ``/entry@devices`` JSON list."""
    devices = _text_attr(entry.attrs, "devices", "/entry", path, required=False)
    count = None
    if devices is not None:
        try:
            value = json.loads(devices)
        except ValueError:
            raise _invalid(path, "/entry@devices is not JSON") from None
        if not isinstance(value, list) or not all(isinstance(d, dict) for d in value):
            raise _invalid(path, "/entry@devices is not a JSON list of objects")
        count = len(value)
    if sweep.get("device_index", getlink=True) is None:
        return
    ds = _dataset(sweep, "device_index", path)
    if _kind(ds) not in "iu" or ds.shape != (n_slots,):
        raise _invalid(path, f"{ds.name} has type {ds.dtype} and shape {ds.shape}, not ({n_slots},) integers")
    index = np.asarray(ds[...], dtype=np.int64)
    top = (count if count is not None else 1) - 1
    if index.size and (index.min() < -1 or index.max() > top):
        raise _invalid(path, f"{ds.name} names a device outside /entry@devices")


def _shown(value: Any) -> str:
    """An attribute's value as a message shows it: ``2``, ``'1'``."""
    if isinstance(value, np.ndarray) and value.shape == ():
        value = value.item()
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, bytes):
        value = value.decode(errors="replace")
    return repr(value) if isinstance(value, str) else str(value)


def _kinds_text(kinds: str) -> str:
    names = {"i": "integer", "u": "unsigned integer", "f": "floating point", "b": "boolean"}
    return " or ".join(dict.fromkeys(names[k] for k in kinds))


def _check_entry_attrs(entry: h5py.Group, path: Path) -> None:
    attrs = entry.attrs
    if "file_format" not in attrs:
        raise _invalid(path, "/entry@file_format is missing")
    version = np.asarray(attrs["file_format"])
    if version.shape != () or version.dtype.kind not in "iu" or int(version) not in KNOWN_FILE_FORMATS:
        known = ", ".join(str(v) for v in KNOWN_FILE_FORMATS)
        raise _invalid(
            path, f"/entry@file_format is {_shown(attrs['file_format'])}; this mpitof reads format {known} "
            "(a newer mpitof wrote it?)"
        )
    status = _text_attr(attrs, "status", "/entry", path, required=True)
    if status not in KNOWN_STATUSES:
        raise _invalid(path, f"/entry@status is {status!r}, not one of {', '.join(KNOWN_STATUSES)}")
    for name in ("source", "mpitof_version", "start_time", "end_time", "writer_host"):
        _text_attr(attrs, name, "/entry", path, required=False)
    planned = _number_attr(attrs, "planned_integration_time_us", "/entry", path)
    if not (math.isfinite(planned) and planned > 0):
        raise _invalid(path, f"/entry@planned_integration_time_us is {planned}")
    for name in ("config", "device"):
        text = _text_attr(attrs, name, "/entry", path, required=False)
        if text is None:
            continue
        try:
            value = json.loads(text)
        except ValueError:
            raise _invalid(path, f"/entry@{name} is not JSON") from None
        if not isinstance(value, dict):
            raise _invalid(path, f"/entry@{name} is not a JSON object")
    if "resumed" in attrs:
        resumed = np.asarray(attrs["resumed"])
        if resumed.ndim != 1 or (resumed.size and resumed.dtype.kind not in "OSU"):
            raise _invalid(path, "/entry@resumed is not a list of times")


def _check_raw(raw: h5py.Dataset, path: Path) -> tuple[int, int, int]:
    shape = raw.shape
    if raw.dtype.kind != "u" or raw.dtype.itemsize != 2:
        raise _invalid(path, f"/entry/sweep/raw has type {raw.dtype}, not uint16")
    if shape is None or len(shape) != 4:
        raise _invalid(path, f"/entry/sweep/raw has shape {shape}, not (F, N, H, W)")
    n_slots, buckets, height, width = (int(v) for v in shape)
    if not 1 <= n_slots <= MAX_FREQUENCY_INDEX:
        raise _invalid(
            path, f"/entry/sweep/raw has {n_slots} frequency slots; a sweep has 1..{MAX_FREQUENCY_INDEX}"
        )
    if buckets not in KNOWN_BUCKET_COUNTS:
        known = " or ".join(str(n) for n in KNOWN_BUCKET_COUNTS)
        raise _invalid(path, f"/entry/sweep/raw has {buckets} buckets per frame, not {known}")
    if not (1 <= height <= SENSOR_HEIGHT and 1 <= width <= SENSOR_WIDTH):
        raise _invalid(
            path, f"/entry/sweep/raw frames are {height} x {width} pixels; the sensor has at most "
            f"{SENSOR_HEIGHT} x {SENSOR_WIDTH}"
        )
    _check_filters(raw, path)
    return n_slots, height, width


def _check_adaptive(entry: h5py.Group, path: Path, n_slots: int) -> None:
    """An adaptive sweep (``/entry@mode = "adaptive"``): ``/entry/adaptive`` with its
    per-slot vectors, the stage log and its elapsed times, and the settings as JSON."""
    mode = _text_attr(entry.attrs, "mode", "/entry", path, required=False)
    if mode is None:
        return
    if mode != MODE_ADAPTIVE:
        raise _invalid(path, f"/entry@mode is {mode!r}; this mpitof knows {MODE_ADAPTIVE!r} (or no @mode)")
    group = _group(entry, "adaptive", path)
    for name in ADAPTIVE_SLOT_FIELDS:
        ds = _dataset(group, name, path)
        if _kind(ds) not in "iub" or ds.shape != (n_slots,):
            raise _invalid(path, f"{ds.name} has type {ds.dtype} and shape {ds.shape}, not ({n_slots},) integers")
        _check_filters(ds, path)
    log = _dataset(group, "stage_log", path)
    elapsed = _dataset(group, "stage_elapsed_s", path)
    rows = stage_log_rows(n_slots)
    if log.dtype.kind != "S" or log.shape != (rows,):
        raise _invalid(path, f"{log.name} has type {log.dtype} and shape {log.shape}, not ({rows},) fixed-length strings")
    if _kind(elapsed) != "f" or elapsed.shape != (rows,):
        raise _invalid(path, f"{elapsed.name} has type {elapsed.dtype} and shape {elapsed.shape}, not ({rows},) floats")
    for ds in (log, elapsed):
        _check_filters(ds, path)
    for name in ("settings", "finished_reason"):
        _text_attr(group.attrs, name, group.name, path, required=True)
    try:
        settings = json.loads(_text_attr(group.attrs, "settings", group.name, path, required=True) or "")
    except ValueError:
        raise _invalid(path, f"{group.name}@settings is not JSON") from None
    if not isinstance(settings, dict):
        raise _invalid(path, f"{group.name}@settings is not a JSON object")


def _check_decomposition(
    group: h5py.Group, path: Path, n_slots: int, height: int, width: int, n_frames: int | None = None
) -> None:
    components: int | None = None
    for name, (rank, kinds, required) in DECOMPOSITION_ARRAYS.items():
        ds = _dataset(group, name, path, required=required)
        if ds is None:
            continue
        if _kind(ds) not in kinds:
            raise _invalid(path, f"{ds.name} has type {ds.dtype}, not {_kinds_text(kinds)}")
        shape = tuple(ds.shape or ())
        if rank == 3:
            if len(shape) != 3 or shape[1:] != (height, width) or not 1 <= shape[0] <= MAX_COMPONENTS:
                raise _invalid(
                    path, f"{ds.name} has shape {shape}, not (K, {height}, {width}) with K in 1..{MAX_COMPONENTS}"
                )
            if components is not None and shape[0] != components:
                raise _invalid(path, f"{ds.name} has {shape[0]} components, depth has {components}")
            components = shape[0]
        elif shape != (height, width):
            raise _invalid(path, f"{ds.name} has shape {shape}, not ({height}, {width})")
        _check_filters(ds, path)
    for name in ("calibration_amplitude", "calibration_phase_rad"):
        if name in group.attrs:
            value = np.asarray(group.attrs[name])
            # one per slot, or one per captured frame (an adaptive sweep's skipped slots have none)
            if value.shape not in ((n_slots,), (n_frames,)) or value.dtype.kind not in "iuf":
                raise _invalid(path, f"{group.name}@{name} is not {n_slots} numbers")


def _check_links(h5: h5py.File, path: Path) -> None:
    """Refuse external links anywhere in the file (a sweep file is self-contained)."""
    seen: set[int] = set()
    todo = [h5]
    links = 0
    while todo:
        group = todo.pop()
        for name in group:
            links += 1
            if links > MAX_LINKS:
                raise _invalid(path, f"it holds more than {MAX_LINKS} links")
            link = group.get(name, getlink=True)
            if isinstance(link, h5py.ExternalLink):
                raise _invalid(
                    path, f"{group.name.rstrip('/')}/{name} is an external link to {link.filename}; "
                    "a sweep file is self-contained"
                )
            if isinstance(link, h5py.HardLink) and group.get(name, getclass=True) is h5py.Group:
                obj = group[name]
                key = hash(obj.id)  # the object's address: a group linked twice is walked once
                if key not in seen:
                    seen.add(key)
                    todo.append(obj)
