"""One big sweep decomposed across Dask workers in bands of rows, as one result.

:func:`solve_split` cuts a sweep file's frames into ``blocks`` bands of rows.
Every step of the decomposition but one is per pixel: the calibration's pixel
maps are cropped to a band (a band is read as a window of the sensor,
:attr:`Sweep.roi <mpitof.capture.reader.Sweep.roi>`), and the solver treats each
pixel alone.  The exception is the noise estimate, a fit pooled over every
sample of the sweep (:func:`mpitof.solver.estimate_noise_sigma`): each band
computes its pixels' share of it (:func:`~mpitof.solver.phasors.noise_samples`),
one task pools them in the pixels' order (:func:`~mpitof.solver.phasors.fit_noise`,
bit for bit the whole sweep's fit), and every band's solve uses that fit.  The
bands' results are assembled and written once, atomically, with the attributes
and fingerprint :func:`mpitof.cluster.task.solve_one` writes.

Every task opens the file itself (read-only) and reads only its rows: no h5py
handle is shared between processes, and the file must be on a file system every
worker sees.  :func:`blocks_for` says how many bands a file needs for one band to
fit a worker's memory.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from mpitof.cluster.task import FINGERPRINT_ATTR, FileResult, SolveParams, prepare_file

__all__ = ["SHARE_FRACTION", "WORKER_CONFIG", "blocks_for", "bytes_per_pixel", "solve_split"]

#: Dask configuration for the clusters that decompose (``dask.config.set(WORKER_CONFIG)``
#: before a ``LocalCluster`` starts; ``null`` in a remote worker's dask configuration).
#: Dask's nannies start workers with ``MALLOC_TRIM_THRESHOLD_=65536``, which also
#: turns off glibc's adaptive mmap threshold: every large temporary array of the
#: solver is then mapped and unmapped afresh, and a calibrated 160 x 120 frame took
#: 31 s on a worker against 8 s in one process (6 s with this setting).
WORKER_CONFIG: dict[str, Any] = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}

#: Fraction of a worker's memory limit one band may use (Dask starts spilling at 60 %).
SHARE_FRACTION = 0.5
#: The solver's working set per pixel beyond the sweep's own arrays (the default
#: method; the OMP baseline works in blocks of 256 pixels whatever the frame).
#: With it, 13.2 kB per pixel at 77 frequencies; tracemalloc measured 10.7 kB per
#: pixel for a whole 160 x 120 frame and 13.0 kB for a band of 30 rows, uncalibrated.
SOLVER_BYTES_PER_PIXEL = 5120

#: Decomposition fields a band sends back, pixel axes first.
_FIELDS = ("depth", "amplitude", "count", "depth_std", "residual", "misfit", "noise_sigma")


def bytes_per_pixel(frames: int, buckets: int = 4) -> int:
    """Estimated peak memory of decomposing one pixel of a sweep, bytes.

    The raw counts (uint16) and their float64 copy for the noise estimate, the
    phasors (complex128: the sweep's, the calibrated copy and the solver's unit-scaled
    one), the noise samples (two float64 and a bool per frame), and the solver's
    working set (:data:`SOLVER_BYTES_PER_PIXEL`).
    """
    f, n = int(frames), int(buckets)
    return f * (2 * n + 8 * n + 3 * 16 + 17) + SOLVER_BYTES_PER_PIXEL


def blocks_for(path: str | Path, workers: int, memory_limit_bytes: int) -> int:
    """How many bands of rows a sweep file needs for one band to fit a worker's share.

    Parameters
    ----------
    path : path-like
        A sweep file.
    workers : int
        Workers of the cluster, >= 1: a file that must be split is cut into a
        multiple of them, so that every worker gets a band.
    memory_limit_bytes : int
        One worker's memory limit (Dask's ``memory_limit``), > 0; a band may use
        :data:`SHARE_FRACTION` of it (:func:`bytes_per_pixel` per pixel).

    Returns
    -------
    int
        1 when the whole file fits; never more than the frames' rows.

    Raises
    ------
    SettingError
        If ``workers`` or ``memory_limit_bytes`` is out of range.
    StorageError
        If the file cannot be read (missing, not a sweep file, damaged).
    """
    from mpitof.errors import SettingError

    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise SettingError(f"workers must be an integer >= 1, got {workers!r}")
    if isinstance(memory_limit_bytes, bool) or not isinstance(memory_limit_bytes, int) or memory_limit_bytes <= 0:
        raise SettingError(f"memory_limit_bytes must be a positive integer, got {memory_limit_bytes!r}")
    frames, buckets, height, width, _ = _frame_shape(path)
    need = height * width * bytes_per_pixel(frames, buckets)
    share = SHARE_FRACTION * memory_limit_bytes
    if need <= share:
        return 1
    blocks = math.ceil(need / share)
    blocks = math.ceil(blocks / workers) * workers
    return max(1, min(blocks, height))


def solve_split(
    client: Any,
    path: str | Path,
    params: SolveParams,
    *,
    blocks: int,
    force: bool = False,
    calibration: Any = None,
) -> FileResult:
    """Decompose one sweep file in ``blocks`` bands of rows on a Dask cluster; never raises for a bad file.

    The result is the one :func:`mpitof.capture.decompose.decompose_file` gives in
    one process (to float rounding; the noise estimate is the whole sweep's), written
    once, atomically, with the same attributes and the ``fingerprint``.  A file
    whose decomposition already has the same fingerprint is skipped unless
    ``force``, as by :func:`mpitof.cluster.task.solve_one`.

    Parameters
    ----------
    client : distributed.Client
    path : path-like
        A sweep file on a file system the workers see at the same path.
    params : SolveParams
    blocks : int
        Bands of rows, 1 .. the frames' height (:func:`blocks_for`).
    force : bool
        Decompose even a file whose decomposition has the same fingerprint.
    calibration : Calibration, optional
        ``params.calibration`` already loaded.

    Returns
    -------
    FileResult
        ``failed`` with a one-line reason for a file that cannot be read or
        decomposed, or a ``blocks`` the file cannot be cut into.
    """
    from mpitof.capture.decompose import _rewrite_bytes, decomposition_record
    from mpitof.capture.output import check_can_create
    from mpitof.capture.rewrite import write_decomposition
    from mpitof.errors import MpitofError, SettingError
    from mpitof.interrupts import critical_section

    start = time.perf_counter()
    path = Path(path)
    try:
        if isinstance(blocks, bool) or not isinstance(blocks, int) or blocks < 1:
            raise SettingError(f"blocks must be an integer >= 1, got {blocks!r}")
        cal, digest, skipped = prepare_file(path, params, calibration, force, start)
        if skipped is not None:
            return skipped
        _, _, height, width, roi = _frame_shape(path)
        if blocks > height:
            raise SettingError(f"{path} has {height} rows of pixels and cannot be split into {blocks} blocks; "
                               f"give at most {height}")
        _check_maps(cal, roi, height, width)
        check_can_create(path, needed_bytes=_rewrite_bytes(path, (height, width), params.max_components))
        bands = [(int(b[0]), int(b[-1]) + 1) for b in np.array_split(np.arange(height), blocks)]
        solve_start = time.perf_counter()
        pieces = _run(client, str(path), bands, params, cal)
        seconds = time.perf_counter() - solve_start
        inputs = pieces[0][1]
        assembled = _Assembled(**{name: np.concatenate([p[0][name] for p in pieces], axis=0) for name in _FIELDS})
        arrays, attrs = decomposition_record(
            assembled, inputs, method=params.method, max_components=params.max_components, seconds=seconds,
            attributes={FINGERPRINT_ATTR: digest},
        )
        with critical_section():  # a Ctrl-C waits until the file is whole again
            write_decomposition(path, arrays, attrs)
    except MpitofError as exc:
        return FileResult(str(path), "failed", str(exc).splitlines()[0] if str(exc) else type(exc).__name__,
                          time.perf_counter() - start)
    return FileResult(str(path), "done", "", time.perf_counter() - start, height * width)


@dataclasses.dataclass(frozen=True)
class _Assembled:
    """The bands' decompositions stacked into the whole frame's, pixel axes first."""

    depth: np.ndarray
    amplitude: np.ndarray
    count: np.ndarray
    depth_std: np.ndarray
    residual: np.ndarray
    misfit: np.ndarray
    noise_sigma: np.ndarray


def _run(client: Any, path: str, bands: list[tuple[int, int]], params: SolveParams, cal: Any) -> list[Any]:
    """The bands' ``(fields, inputs)``, in order: noise samples, their pooled fit, then the solves."""
    fit: Any = None
    if params.noise_sigma is None:
        samples = [client.submit(_band_noise, path, band, pure=False) for band in bands]
        fit = client.submit(_pool_noise, samples, pure=False)
    shared = client.scatter(cal) if cal is not None else None
    solves = [
        client.submit(_band_solve, path, band, params, shared, fit, pure=False)
        for band in bands
    ]
    try:
        return list(client.gather(solves))
    finally:
        for future in solves:
            future.cancel()


def _band_noise(path: str, band: tuple[int, int]) -> Any:
    """The noise samples of rows ``band`` of the sweep in ``path`` (a worker's task)."""
    from mpitof import solver
    from mpitof.capture.reader import load_sweep
    from mpitof.solver.phasors import noise_samples

    sweep = load_sweep(path, rows=band)
    return noise_samples(sweep.raw, mask=solver.saturation_mask(sweep.raw))


def _pool_noise(samples: list[Any]) -> Any:
    """The whole sweep's noise fit from its bands' samples, in order (a worker's task)."""
    from mpitof.solver.phasors import fit_noise

    return fit_noise(samples)


def _band_solve(path: str, band: tuple[int, int], params: SolveParams, cal: Any, fit: Any) -> tuple[dict, Any]:
    """Decompose rows ``band`` of the sweep in ``path`` (a worker's task).

    Returns the decomposition's fields (pixel axes first) and the solver's inputs
    without their per-pixel arrays (the attributes and model are what the file records).
    """
    from mpitof.capture.decompose import _solve
    from mpitof.capture.reader import load_sweep

    sweep = load_sweep(path, rows=band)
    result, _, inputs = _solve(
        sweep,
        max_components=params.max_components,
        method=params.method,
        noise_sigma=params.noise_sigma,
        calibration=cal,
        harmonics=params.harmonics,
        amplitudes=params.amplitudes,
        noise_fit=fit,
    )
    fields = {name: np.asarray(getattr(result, name)) for name in _FIELDS}
    light = dataclasses.replace(inputs, z=np.empty(0, dtype=np.complex128), noise_scale=1.0, depth_offset_m=None)
    return fields, light


def _frame_shape(path: str | Path) -> tuple[int, int, int, int, tuple[int, int, int, int] | None]:
    """``(captured frames, buckets, height, width, roi)`` of a sweep file, without reading its frames."""
    from mpitof.capture.layout import open_sweep_file
    from mpitof.capture.sampling import file_roi_of
    from mpitof.capture.swmr import hdf5_reason
    from mpitof.errors import DamagedSweepFile

    with open_sweep_file(path) as h5:
        try:
            sweep = h5["entry/sweep"]
            shape = sweep["raw"].shape
            frames = int(np.count_nonzero(sweep["captured"][...]))
            roi = file_roi_of(h5["entry"].attrs)
        except (OSError, RuntimeError, KeyError) as exc:
            raise DamagedSweepFile(f"truncated or damaged file: {path}: {hdf5_reason(exc)}") from None
    return frames, int(shape[1]), int(shape[2]), int(shape[3]), roi


def _check_maps(cal: Any, roi: tuple[int, int, int, int] | None, height: int, width: int) -> None:
    """Refuse, as one process would, pixel maps of another size than a whole-sensor sweep's frames.

    (A band is read as a window, whose maps are cropped: without this a calibration
    made at another frame size would be cropped instead of refused.)
    """
    from mpitof.calibration import Calibration
    from mpitof.errors import CalibrationError

    if roi is not None or not isinstance(cal, Calibration) or cal.pixel_maps is None:
        return
    maps = cal.pixel_maps
    if maps.shape != (height, width):
        label = str(cal.path) if cal.path else f"calibration {cal.calibration_id}"
        raise CalibrationError(
            f"{label} has pixel maps of {maps.shape[1]}x{maps.shape[0]} pixels but the sweep's frames "
            f"are {width}x{height}; calibrate at the frame size you capture"
        )
