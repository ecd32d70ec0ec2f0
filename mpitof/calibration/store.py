"""Calibration files (HDF5), layout in ``docs/calibration.md``.

::

    /                       @NX_class=NXroot  @default="calibration"
    /calibration            @NX_class=NXdata  @signal="phase_rad"  @axes=["frequency_index"]
        @file_kind "mpitof calibration", @format_version 1, @calibration_id
        @serial_number, @firmware_version, @source, @temperature_c, @created,
        @integration_time_us, @distances_m, @pixels_used, @distance_mismatch_m,
        @delay_m, @phase_offset_rad, @amplitude_ripple, @device (JSON), @sweeps,
        @mpitof_version
        frequency_index, frequency_hz, response (complex), amplitude, phase_rad,
        phase_std_rad, amplitude_std, residual_phase_rad, phase_departure_rad   (F,)

A file is written beside its final name and renamed over it, so a crash never leaves
half a calibration behind.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import h5py
import numpy as np

from mpitof.calibration.model import Calibration
from mpitof.capture.files import replace_synced
from mpitof.errors import CalibrationError, StorageError

#: Value of ``/calibration@file_kind``.
FILE_KIND = "mpitof calibration"
#: Version of the layout written here (``/calibration@format_version``).
FORMAT_VERSION = 1

_ARRAYS = (
    "phase_std_rad",
    "amplitude_std",
    "residual_phase_rad",
    "phase_departure_rad",
)


def save_calibration(calibration: Calibration, path: str | os.PathLike, *, overwrite: bool = False) -> Calibration:
    """Write a calibration file.

    Parameters
    ----------
    calibration : Calibration
    path : path-like
        The file to write.
    overwrite : bool, optional
        Replace an existing file (default: refuse).

    Returns
    -------
    Calibration
        The same calibration with ``path`` set.

    Raises
    ------
    StorageError
        If the file exists and ``overwrite`` is false, or it cannot be written.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise StorageError(f"{path}: exists; choose another name or pass --force to replace it")
    if path.is_dir():
        raise StorageError(f"{path}: is a directory; give a file name such as {path / 'calibration.h5'}")
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as h5:
            _write(h5, calibration)
        replace_synced(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        reason = exc.strerror or str(exc)
        raise StorageError(f"{path}: cannot write the calibration file: {reason}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return _with_path(calibration, path)


def load_calibration(path: str | os.PathLike) -> Calibration:
    """Read a calibration file written by :func:`save_calibration`.

    Raises
    ------
    CalibrationError
        If the file does not exist, is not HDF5, or is not an mpitof calibration
        (for instance a sweep file given by mistake).
    """
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: calibration file not found")
    try:
        h5 = h5py.File(path, "r")
    except OSError as exc:
        raise CalibrationError(f"{path}: not a readable HDF5 file ({exc})") from None
    with h5:
        group = h5.get("calibration")
        kind = _text(group.attrs.get("file_kind", "")) if isinstance(group, h5py.Group) else ""
        if kind != FILE_KIND:
            hint = "; it is a sweep file, not a calibration" if "entry/sweep" in h5 else ""
            raise CalibrationError(f"{path}: not an mpitof calibration file (no /calibration){hint}")
        version = int(group.attrs.get("format_version", 0))
        if version != FORMAT_VERSION:
            raise CalibrationError(
                f"{path}: calibration format {version} is not supported (this mpitof reads {FORMAT_VERSION})"
            )
        try:
            return _read(group, path)
        except KeyError as exc:
            raise CalibrationError(f"{path}: calibration file lacks {exc}") from None


def _write(h5: h5py.File, cal: Calibration) -> None:
    h5.attrs["NX_class"] = "NXroot"
    h5.attrs["default"] = "calibration"
    g = h5.create_group("calibration")
    g.attrs["NX_class"] = "NXdata"
    g.attrs["signal"] = "phase_rad"
    g.attrs["auxiliary_signals"] = ["amplitude"]
    g.attrs["axes"] = ["frequency_index"]
    g.attrs["file_kind"] = FILE_KIND
    g.attrs["format_version"] = FORMAT_VERSION
    g.attrs["calibration_id"] = cal.calibration_id
    for key in ("serial_number", "firmware_version", "source", "created", "mpitof_version"):
        g.attrs[key] = getattr(cal, key)
    for key in ("temperature_c", "integration_time_us", "delay_m", "phase_offset_rad", "amplitude_ripple"):
        g.attrs[key] = float(getattr(cal, key))
    g.attrs["distances_m"] = np.asarray(cal.distances_m, dtype=np.float64)
    g.attrs["pixels_used"] = np.asarray(cal.pixels_used, dtype=np.int64)
    g.attrs["distance_mismatch_m"] = math.nan if cal.distance_mismatch_m is None else float(cal.distance_mismatch_m)
    g.attrs["device"] = json.dumps(cal.device, sort_keys=True, default=str)
    g.attrs["sweeps"] = json.dumps(list(cal.sweeps))
    g.create_dataset("frequency_index", data=np.asarray(cal.frequency_index, dtype=np.int32))
    hz = g.create_dataset("frequency_hz", data=np.asarray(cal.frequency_hz, dtype=np.float64))
    hz.attrs["units"] = "Hz"
    g.create_dataset("response", data=np.asarray(cal.response, dtype=np.complex128))
    g.create_dataset("amplitude", data=np.abs(cal.response))
    phase = g.create_dataset("phase_rad", data=np.angle(cal.response))
    phase.attrs["units"] = "rad"
    for name in _ARRAYS:
        ds = g.create_dataset(name, data=np.asarray(getattr(cal, name), dtype=np.float64))
        if name.endswith("_rad"):
            ds.attrs["units"] = "rad"


def _read(g: h5py.Group, path: Path) -> Calibration:
    a = g.attrs
    mismatch = float(a["distance_mismatch_m"])
    sweeps = json.loads(_text(a.get("sweeps", "[]")))
    cal = Calibration(
        frequency_index=np.asarray(g["frequency_index"][...], dtype=np.int64),
        frequency_hz=np.asarray(g["frequency_hz"][...], dtype=np.float64),
        response=np.asarray(g["response"][...], dtype=np.complex128),
        **{name: np.asarray(g[name][...], dtype=np.float64) for name in _ARRAYS},
        delay_m=float(a["delay_m"]),
        phase_offset_rad=float(a["phase_offset_rad"]),
        amplitude_ripple=float(a["amplitude_ripple"]),
        distances_m=tuple(float(d) for d in np.atleast_1d(a["distances_m"])),
        pixels_used=tuple(int(n) for n in np.atleast_1d(a["pixels_used"])),
        distance_mismatch_m=None if math.isnan(mismatch) else mismatch,
        serial_number=_text(a["serial_number"]),
        firmware_version=_text(a["firmware_version"]),
        source=_text(a["source"]),
        temperature_c=float(a["temperature_c"]),
        integration_time_us=float(a["integration_time_us"]),
        created=_text(a["created"]),
        device=json.loads(_text(a["device"])),
        sweeps=tuple(str(s) for s in sweeps),
        mpitof_version=_text(a["mpitof_version"]),
        path=path,
    )
    stored = _text(a.get("calibration_id", ""))
    if stored and stored != cal.calibration_id:
        raise CalibrationError(
            f"{path}: the response does not match its recorded fingerprint {stored} "
            "(the file was altered); make a new calibration"
        )
    return cal


def _with_path(cal: Calibration, path: Path) -> Calibration:
    return dataclasses.replace(cal, path=path)


def _text(value: object) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)
