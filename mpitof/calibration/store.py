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
        format 2 adds @phase_steps, @thermal_coefficient_m_per_c,
        @thermal_coefficient_std_m_per_c, @thermal_measured, @temperature_span_c,
        harmonic_orders (M,), harmonic_coefficients (F, M) complex
    /calibration/pixel_maps  (format 2)  delay_m, gain, offset_counts, dark_phasor,
        leak_coefficient, measured   (H, W)

A calibration without harmonics, maps or a measured temperature coefficient is
written as format 1, which older mpitof reads; format 1 files load as such a
calibration.  A file is written beside its final name and renamed over it, so a
crash never leaves half a calibration behind.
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
from mpitof.calibration.pixelmaps import PixelMaps
from mpitof.capture.files import replace_synced
from mpitof.errors import CalibrationError, SolverError, StorageError
from mpitof.solver.harmonics import Harmonics

#: Value of ``/calibration@file_kind``.
FILE_KIND = "mpitof calibration"
#: Version of the layout with harmonics, pixel maps and the temperature coefficient.
FORMAT_VERSION = 2
#: Versions this mpitof reads (1: the response alone).
READABLE_VERSIONS = (1, 2)
#: Units of the pixel maps.
_MAP_UNITS = {"delay_m": "m", "offset_counts": "counts"}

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
        if version not in READABLE_VERSIONS:
            readable = ", ".join(str(v) for v in READABLE_VERSIONS)
            raise CalibrationError(
                f"{path}: calibration format {version} is not supported (this mpitof reads {readable})"
            )
        try:
            return _read(group, path, version)
        except KeyError as exc:
            raise CalibrationError(f"{path}: calibration file lacks {exc}") from None
        except (SolverError, ValueError) as exc:
            raise CalibrationError(f"{path}: malformed calibration data: {exc}") from None


def _write(h5: h5py.File, cal: Calibration) -> None:
    h5.attrs["NX_class"] = "NXroot"
    h5.attrs["default"] = "calibration"
    g = h5.create_group("calibration")
    g.attrs["NX_class"] = "NXdata"
    g.attrs["signal"] = "phase_rad"
    g.attrs["auxiliary_signals"] = ["amplitude"]
    g.attrs["axes"] = ["frequency_index"]
    g.attrs["file_kind"] = FILE_KIND
    extended = cal.harmonics is not None or cal.pixel_maps is not None or cal.thermal_measured
    g.attrs["format_version"] = FORMAT_VERSION if extended else 1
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
    if extended:
        _write_extension(g, cal)


def _write_extension(g: h5py.Group, cal: Calibration) -> None:
    g.attrs["phase_steps"] = int(cal.phase_steps)
    g.attrs["n_buckets"] = int(cal.n_buckets)
    g.attrs["thermal_coefficient_m_per_c"] = float(cal.thermal_coefficient_m_per_c)
    g.attrs["thermal_coefficient_std_m_per_c"] = float(cal.thermal_coefficient_std_m_per_c)
    g.attrs["thermal_measured"] = bool(cal.thermal_measured)
    g.attrs["temperature_span_c"] = float(cal.temperature_span_c)
    if cal.harmonics is not None:
        g.create_dataset("harmonic_orders", data=np.asarray(cal.harmonics.orders, dtype=np.int64))
        g.create_dataset("harmonic_coefficients", data=np.asarray(cal.harmonics.coefficients, dtype=np.complex128))
    if cal.pixel_maps is not None:
        maps = g.create_group("pixel_maps")
        for name in PixelMaps.FIELDS:
            value = np.asarray(getattr(cal.pixel_maps, name))
            ds = maps.create_dataset(name, data=value.astype(np.uint8) if value.dtype == np.bool_ else value)
            if name in _MAP_UNITS:
                ds.attrs["units"] = _MAP_UNITS[name]


def _read_extension(g: h5py.Group) -> dict[str, object]:
    a = g.attrs
    out: dict[str, object] = {
        "phase_steps": int(a.get("phase_steps", 0)),
        "n_buckets": int(a.get("n_buckets", 4)),
        "thermal_coefficient_m_per_c": float(a.get("thermal_coefficient_m_per_c", 0.0)),
        "thermal_coefficient_std_m_per_c": float(a.get("thermal_coefficient_std_m_per_c", math.nan)),
        "thermal_measured": bool(a.get("thermal_measured", False)),
        "temperature_span_c": float(a.get("temperature_span_c", math.nan)),
    }
    if "harmonic_orders" in g:
        out["harmonics"] = Harmonics(
            np.asarray(g["harmonic_orders"][...], dtype=np.int64),
            np.asarray(g["harmonic_coefficients"][...], dtype=np.complex128),
        )
    maps = g.get("pixel_maps")
    if isinstance(maps, h5py.Group):
        out["pixel_maps"] = PixelMaps(**{name: maps[name][...] for name in PixelMaps.FIELDS})
    return out


def _read(g: h5py.Group, path: Path, version: int) -> Calibration:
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
        **(_read_extension(g) if version >= 2 else {}),  # type: ignore[arg-type]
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
