"""The in-memory form of a sweep, and reading one back from its file.

Owns :class:`Sweep`, what a capture returns and what :func:`load_sweep` reads: the
raw stack of the frames that were captured, their read-back headers, the file's
metadata and, once solved, its decomposition.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from mpitof.capture.fileformat import MODE_ADAPTIVE, STATUS_COMPLETE
from mpitof.capture.layout import open_sweep_file
from mpitof.capture.sampling import file_roi_of
from mpitof.capture.swmr import hdf5_reason
from mpitof.capture.validate import DECOMPOSITION_ARRAYS
from mpitof.errors import DamagedSweepFile


@dataclasses.dataclass
class Sweep:
    """A captured (possibly partial) sweep.

    Attributes
    ----------
    raw : (F, N, H, W) uint16 ndarray
        Raw N-bucket counts of the captured frames, ordered as planned (N = 4, or
        8 for a sweep captured so; :attr:`buckets`); an adaptive sweep's frames
        are in capture order.
    frequency_index : (F,) int ndarray
        Index n of each frame.
    frequency_hz : (F,) float64 ndarray
        Modulation frequency read back from the board for each frame.
    integration_time_us, frame_counter, timestamp_s, temperature_c : (F,) ndarray
        The rest of each frame's header.
    metadata : dict
        ``status``, ``source``, ``device``, ``config``, ``start_time``,
        ``end_time``, ``mpitof_version``, ``missing_indices`` (planned but not
        captured) and, for a file, ``path``.
    path : Path or None
        The sweep file, when there is one.
    decomposition : dict of ndarray or None
        From ``/entry/decomposition`` when the file has been solved, in the axis
        order of :func:`mpitof.solver.decompose`: ``depth``, ``amplitude`` and
        ``depth_std`` (H, W, K), ``count`` and ``residual`` (H, W), and ``attrs``
        (the group's attributes).
    phase_shift_steps : (F,) int ndarray
        Phase shift of each frame, PLL steps (0 for a file from before format 1.1).
    phase_shift_rad : (F,) float64 ndarray
        The same as a phase of the fundamental at the frame's frequency, radians.
    roi : (int, int, int, int) or None
        The readout window ``(x0, x1, y0, y1)`` in sensor pixels, half-open, that
        ``raw``'s (H, W) cover (``/entry@roi``); None: the whole sensor (a file
        without ``@roi``, from before format 1.2 or captured without a window).
    """

    raw: np.ndarray
    frequency_index: np.ndarray
    frequency_hz: np.ndarray
    integration_time_us: np.ndarray
    frame_counter: np.ndarray
    timestamp_s: np.ndarray
    temperature_c: np.ndarray
    metadata: dict[str, Any]
    path: Path | None = None
    decomposition: dict[str, np.ndarray] | None = None
    phase_shift_steps: np.ndarray | None = None
    phase_shift_rad: np.ndarray | None = None
    roi: tuple[int, int, int, int] | None = None

    def __post_init__(self) -> None:
        n = int(self.raw.shape[0])
        if self.phase_shift_steps is None:
            self.phase_shift_steps = np.zeros(n, dtype="i4")
        if self.phase_shift_rad is None:
            self.phase_shift_rad = np.zeros(n, dtype="f8")

    @property
    def buckets(self) -> int:
        """Buckets per frame, N."""
        return int(self.raw.shape[1])

    @property
    def origin(self) -> tuple[int, int]:
        """(x0, y0): the sensor pixel of ``raw[..., 0, 0]`` ((0, 0) for the whole sensor)."""
        return (0, 0) if self.roi is None else (int(self.roi[0]), int(self.roi[2]))

    @property
    def status(self) -> str:
        """``complete``, ``in_progress`` or ``aborted``."""
        return str(self.metadata.get("status", ""))

    @property
    def complete(self) -> bool:
        """Whether every planned frequency was captured."""
        return self.status == STATUS_COMPLETE and not self.metadata.get("missing_indices")

    def phasors(self) -> np.ndarray:
        """Complex phasors z of shape (H, W, F) by the paper's eq. 4,
        ``z = (m0 - m2) + 1j*(m3 - m1)`` (its N-bucket form for 8 buckets,
        :func:`mpitof.solver.phasors`)."""
        from mpitof.solver import phasors

        return phasors(self.raw)

    def __len__(self) -> int:
        return int(self.raw.shape[0])

    def _repr_html_(self) -> str:
        """Jupyter's view: thumbnails and a summary table (:func:`mpitof.notebook.sweep_html`)."""
        from mpitof.notebook import sweep_html

        return sweep_html(self)


def load_sweep(path: str | Path, *, rows: tuple[int, int] | None = None) -> Sweep:
    """Load a sweep file: its captured frames, headers, metadata and decomposition.

    Works on complete files, files being written and files left by a killed writer.
    The file's layout is checked first (:func:`mpitof.capture.validate.check_layout`).

    Parameters
    ----------
    path : path-like
    rows : (int, int), optional
        Read only the frames' rows ``r0:r1`` (a band of pixels; the rest of the
        file as usual): ``raw`` is (F, N, r1 - r0, W), the decomposition is
        cropped alike, and ``roi`` is the band's window on the sensor.

    Returns
    -------
    Sweep
        Its ``decomposition`` arrays are in the axis order of
        :func:`mpitof.solver.decompose`: ``depth``, ``amplitude`` and ``depth_std``
        (H, W, K), ``count`` and ``residual`` (H, W).  (The file stores the
        per-path maps as (K, H, W), an image stack in silx view or h5web.)

    Raises
    ------
    StorageError
        If the file is missing.
    InvalidSweepFile
        If it is not a sweep file this version can read.
    DamagedSweepFile
        If it is truncated or damaged, including a frame that cannot be read.
    """
    path = Path(path)
    with open_sweep_file(path) as h5:
        try:
            return _read_sweep(h5, path, rows)
        except (OSError, RuntimeError) as exc:  # a chunk or heap past a cut, a bad checksum
            raise DamagedSweepFile(f"truncated or damaged file: {path}: {hdf5_reason(exc)}") from None


def _read_sweep(h5: Any, path: Path, rows: tuple[int, int] | None = None) -> Sweep:
    entry = h5["entry"]
    sweep = entry["sweep"]
    band = slice(None) if rows is None else slice(int(rows[0]), int(rows[1]))
    captured = np.asarray(sweep["captured"][...], dtype=bool)
    positions = np.flatnonzero(captured)
    adaptive = entry.get("adaptive") if entry.attrs.get("mode") in (MODE_ADAPTIVE, MODE_ADAPTIVE.encode()) else None
    if adaptive is not None:  # frames in capture order
        order = np.asarray(adaptive["capture_order"][...], dtype=np.int64)[positions]
        positions = positions[np.argsort(np.where(order >= 0, order, np.iinfo(np.int64).max), kind="stable")]
    slots = np.sort(positions)  # h5py reads ascending slots; reordered after
    shape = sweep["raw"].shape
    if rows is None:
        raw = sweep["raw"][slots] if slots.size else np.zeros((0, *shape[1:]), "u2")
    else:
        height = len(range(*band.indices(shape[2])))
        raw = sweep["raw"][slots, :, band] if slots.size else np.zeros((0, shape[1], height, shape[3]), "u2")
    if adaptive is not None and slots.size:
        raw = np.asarray(raw)[np.searchsorted(slots, positions)]
    indices = np.asarray(sweep["frequency_index"][...])

    def col(name: str, dtype: str, absent: float = 0) -> np.ndarray:
        if name not in sweep:  # a per-frame dataset newer than the file (format 1.0: no shift)
            return np.full(positions.size, absent, dtype=dtype)
        return np.asarray(sweep[name][...], dtype=dtype)[positions]

    metadata: dict[str, Any] = {}
    for key, value in entry.attrs.items():
        if isinstance(value, bytes):
            value = value.decode()
        if key in ("config", "device", "devices"):
            value = json.loads(value)  # a JSON object: checked by the layout
        elif key == "auto_exposure":  # JSON written by auto-exposure; kept as text if unreadable
            try:
                value = json.loads(value)
            except ValueError:
                pass
        elif isinstance(value, np.ndarray):
            value = [v.decode() if isinstance(v, bytes) else v for v in value.tolist()]
        elif isinstance(value, np.generic):
            value = value.item()
        metadata[key] = value
    metadata["missing_indices"] = [int(n) for n in indices[~captured]]
    if adaptive is not None:
        metadata["adaptive"] = _adaptive_metadata(adaptive, indices, captured, positions)
        metadata["missing_indices"] = (
            [] if metadata.get("status") == STATUS_COMPLETE else metadata["adaptive"]["pending_indices"]
        )
    metadata["path"] = str(path)
    decomposition = None
    if "decomposition" in entry:
        group = entry["decomposition"]
        decomposition = {}
        for name in DECOMPOSITION_ARRAYS:
            if name in group:
                value = group[name][...]
                value = value[:, band] if value.ndim == 3 else value[band]
                decomposition[name] = np.moveaxis(value, 0, -1) if value.ndim == 3 else value
        decomposition["attrs"] = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in group.attrs.items()}
    return Sweep(
        raw=np.asarray(raw),
        frequency_index=indices[positions].astype("i4"),
        frequency_hz=col("frequency_hz", "f8"),
        integration_time_us=col("integration_time_us", "f8"),
        frame_counter=col("frame_counter", "i8"),
        timestamp_s=col("timestamp", "f8"),
        temperature_c=col("temperature_c", "f8"),
        metadata=metadata,
        path=path,
        decomposition=decomposition,
        phase_shift_steps=col("phase_shift_steps", "i4"),
        phase_shift_rad=col("phase_shift_rad", "f8"),
        roi=_band_roi(file_roi_of(entry.attrs), shape, rows),
    )


def _band_roi(
    roi: tuple[int, int, int, int] | None, shape: tuple[int, ...], rows: tuple[int, int] | None
) -> tuple[int, int, int, int] | None:
    """The sensor window of rows ``r0:r1`` of frames that cover ``roi`` (None: the whole sensor)."""
    if rows is None:
        return roi
    x0, x1, y0, _ = roi if roi is not None else (0, int(shape[3]), 0, int(shape[2]))
    r0, r1, _ = slice(int(rows[0]), int(rows[1])).indices(int(shape[2]))
    return (x0, x1, y0 + r0, y0 + max(r0, r1))


def _adaptive_metadata(group: Any, indices: np.ndarray, captured: np.ndarray, positions: np.ndarray) -> dict[str, Any]:
    """``metadata["adaptive"]`` of an adaptive file (``docs/file-format.md``)."""
    log = [bytes(row).decode(errors="replace") for row in group["stage_log"][...]]
    elapsed = np.asarray(group["stage_elapsed_s"][...], dtype=np.float64)
    stages: list[dict[str, Any]] = []
    stage_elapsed: list[float] = []
    for text, seconds in zip(log, elapsed, strict=True):
        if not text:
            break
        try:
            row = json.loads(text)
        except ValueError:  # a row cut by a kill mid-write: the log ends before it
            break
        if not isinstance(row, dict):
            break
        stages.append(row)
        stage_elapsed.append(float(seconds))
    skipped = np.asarray(group["skipped"][...], dtype=bool)
    stage = np.asarray(group["stage"][...], dtype=np.int64)
    planned = {int(n) for row in stages if not row.get("finished") for n in row.get("frequencies", ())}
    pending = [int(n) for n, done in zip(indices, captured, strict=True) if not done and int(n) in planned]
    attrs = group.attrs
    return {
        "settings": json.loads(_text(attrs.get("settings", "{}"))),
        "candidates": [int(n) for n in indices],
        "stages": stages,
        "stage_elapsed_s": stage_elapsed,
        "capture_order": [int(n) for n in indices[positions]],
        "stage_of_frame": [int(s) for s in stage[positions]],
        "skipped_indices": [int(n) for n in indices[skipped & ~captured]],
        "pending_indices": pending,
        "finished": bool(attrs.get("finished", False)),
        "finished_reason": _text(attrs.get("finished_reason", "")),
        "budget_exhausted": bool(attrs.get("budget_exhausted", False)),
    }


def _text(value: Any) -> str:
    return value.decode(errors="replace") if isinstance(value, bytes) else str(value)
