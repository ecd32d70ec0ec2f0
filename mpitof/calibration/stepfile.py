"""Phase-step sweeps in files, so a calibration can be made again from what was captured.

::

    /                       @NX_class=NXroot  @default="phase_steps"
    /phase_steps            @NX_class=NXdata  @signal="raw"
        @file_kind "mpitof phase-step sweep", @format_version 1
        @integration_time_us, @device (JSON), @source, @mpitof_version
        raw              (K, N, H, W) uint16  every frame, in capture order
        frequency_index  (K,) int32
        frequency_hz     (K,) float64   read back, Hz
        phase_shift_rad  (K,) float64   the shift each frame was taken at
        temperature_c    (K,) float64   board temperature of each frame
        dark             (D, N, H, W) uint16  the short exposures (absent when none)

The frames are written at the end of the capture, beside the final name and
renamed over it, so a crash never leaves half a file behind.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np

from mpitof import __version__
from mpitof.calibration.phasestep import PhaseStepFrames
from mpitof.capture.files import replace_synced
from mpitof.errors import CalibrationError, StorageError

#: Value of ``/phase_steps@file_kind``.
FILE_KIND = "mpitof phase-step sweep"
#: Version of the layout.
FORMAT_VERSION = 1
_COLUMNS = (
    ("frequency_index", np.int32),
    ("frequency_hz", np.float64),
    ("phase_shift_rad", np.float64),
    ("temperature_c", np.float64),
)


def save_phase_steps(frames: PhaseStepFrames, path: str | os.PathLike) -> Path:
    """Write a phase-step sweep to a new file.

    Raises
    ------
    StorageError
        If the file exists or cannot be written.
    """
    path = Path(path)
    if path.exists():
        raise StorageError(f"{path}: exists; choose another name")
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as h5:
            h5.attrs["NX_class"] = "NXroot"
            h5.attrs["default"] = "phase_steps"
            g = h5.create_group("phase_steps")
            g.attrs.update(
                {
                    "NX_class": "NXdata",
                    "signal": "raw",
                    "file_kind": FILE_KIND,
                    "format_version": FORMAT_VERSION,
                    "integration_time_us": float(frames.integration_time_us),
                    "device": json.dumps(frames.metadata.get("device") or {}, sort_keys=True, default=str),
                    "source": str(frames.metadata.get("source", "")),
                    "mpitof_version": __version__,
                }
            )
            g.create_dataset("raw", data=np.asarray(frames.raw, dtype=np.uint16), compression="gzip", compression_opts=1)
            for name, dtype in _COLUMNS:
                g.create_dataset(name, data=np.asarray(getattr(frames, name), dtype=dtype))
            g["phase_shift_rad"].attrs["units"] = "rad"
            g["temperature_c"].attrs["units"] = "degC"
            if frames.dark is not None:
                g.create_dataset("dark", data=np.asarray(frames.dark, dtype=np.uint16))
        replace_synced(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise StorageError(f"{path}: cannot write the phase-step sweep: {exc.strerror or exc}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def is_phase_step_file(path: str | os.PathLike) -> bool:
    """True when ``path`` is an HDF5 file written by :func:`save_phase_steps`."""
    try:
        with h5py.File(path, "r") as h5:
            group = h5.get("phase_steps")
            return isinstance(group, h5py.Group) and _text(group.attrs.get("file_kind", "")) == FILE_KIND
    except OSError:
        return False


def load_phase_steps(path: str | os.PathLike) -> PhaseStepFrames:
    """Read a phase-step sweep written by :func:`save_phase_steps`.

    Raises
    ------
    CalibrationError
        If the file is missing, not HDF5, not a phase-step sweep, of another
        format version, or malformed.
    """
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: phase-step sweep not found")
    if not is_phase_step_file(path):
        raise CalibrationError(f"{path}: not an mpitof phase-step sweep (no /phase_steps)")
    with h5py.File(path, "r") as h5:
        g = h5["phase_steps"]
        version = int(g.attrs.get("format_version", 0))
        if version != FORMAT_VERSION:
            raise CalibrationError(f"{path}: phase-step sweep format {version} is not supported (this mpitof reads 1)")
        try:
            device = json.loads(_text(g.attrs["device"]))
            return PhaseStepFrames(
                raw=g["raw"][...],
                **{name: g[name][...] for name, _ in _COLUMNS},
                integration_time_us=float(g.attrs["integration_time_us"]),
                dark=g["dark"][...] if "dark" in g else None,
                metadata={"device": device, "source": _text(g.attrs.get("source", "")), "path": str(path)},
            )
        except KeyError as exc:
            raise CalibrationError(f"{path}: phase-step sweep lacks {exc}") from None


def _text(value: object) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)
