"""Decomposing a sweep file and storing the result in it."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np

from mpitof.capture.output import check_can_create
from mpitof.capture.reader import Sweep, load_sweep
from mpitof.capture.rewrite import write_decomposition
from mpitof.errors import SolverError
from mpitof.interrupts import critical_section


@dataclasses.dataclass(frozen=True)
class ComponentSummary:
    """Median depth and pixel count of the k-th component over the frame."""

    component: int
    pixels: int
    median_depth_m: float
    iqr_depth_m: float
    median_amplitude: float


@dataclasses.dataclass(frozen=True)
class SolveSummary:
    """What a decomposition of one sweep found."""

    path: Path | None
    method: str
    max_components: int
    solve_time_s: float
    components: list[ComponentSummary]
    count_histogram: dict[int, int]
    calibration: str = ""

    def lines(self) -> list[str]:
        """Human-readable summary, one line per component."""
        out = [
            f"decomposition: method={self.method}, K<={self.max_components}, "
            f"{self.solve_time_s:.2f} s; pixels by path count: "
            + ", ".join(f"{k}: {v}" for k, v in sorted(self.count_histogram.items()))
        ]
        if self.calibration:
            out.append(f"  calibrated with {self.calibration}")
        else:
            out.append(
                "  uncalibrated: depths include the camera's own cable and electronics delay, "
                "and its response can add spurious paths (calibrate: mpitof calibrate --distance D)"
            )
        for c in self.components:
            if c.pixels == 0:
                out.append(f"  component {c.component + 1}: none found")
            else:
                out.append(
                    f"  component {c.component + 1}: median depth {c.median_depth_m:.3f} m "
                    f"(IQR {c.iqr_depth_m:.3f} m) over {c.pixels} pixels, "
                    f"median amplitude {c.median_amplitude:.1f}"
                )
        return out

    def _repr_html_(self) -> str:
        """Jupyter's view: a summary table (:func:`mpitof.notebook.summary_html`)."""
        from mpitof.notebook import summary_html

        return summary_html(self)


def summarise(depth: np.ndarray, amplitude: np.ndarray, count: np.ndarray) -> list[ComponentSummary]:
    """Per-component summary of (H, W, K) depth and amplitude maps."""
    out = []
    for k in range(depth.shape[-1]):
        d = depth[..., k]
        ok = np.isfinite(d)
        if ok.any():
            q1, med, q3 = np.percentile(d[ok], [25, 50, 75])
            amp = float(np.median(amplitude[..., k][ok]))
        else:
            q1 = med = q3 = amp = float("nan")
        out.append(ComponentSummary(k, int(ok.sum()), float(med), float(q3 - q1), amp))
    return out


#: Values of the harmonic-correction and amplitude-model choices.
HARMONIC_CHOICES = ("auto", "on", "off")
AMPLITUDE_CHOICES = ("auto", "complex", "physical")


@dataclasses.dataclass(frozen=True)
class SolverInputs:
    """What the solver is given for one sweep, and what the caller does with its depths.

    Attributes
    ----------
    z : (H, W, F) complex ndarray
        Phasors (with a full calibration: the leak removed and divided by the gain map).
    response : (F,) complex128 ndarray or None
        ``h(f)`` for the solver's ``calibration=``.
    harmonics : Harmonics or None
    amplitudes : str
        ``"complex"`` or ``"physical"``.
    noise_scale : (H, W) float64 ndarray or float
        Factor of the raw phasor noise in ``z`` (1 / gain map).
    depth_offset_m : (H, W) float64 ndarray or None
        Subtracted from every depth the solver returns (the delay map and thermal drift).
    attributes : dict
        What ``/entry/decomposition`` records about the calibration and the model.
    """

    z: np.ndarray
    response: np.ndarray | None
    harmonics: Any
    amplitudes: str
    noise_scale: Any
    depth_offset_m: np.ndarray | None
    attributes: dict[str, Any]


def solver_inputs(
    sweep: Sweep,
    calibration: Any = None,
    *,
    harmonics: str = "auto",
    amplitudes: str = "auto",
) -> SolverInputs:
    """Apply a calibration to a sweep and choose the solver's model.

    Parameters
    ----------
    sweep : Sweep
    calibration : Calibration or (F,) array_like of complex, optional
        A loaded :class:`~mpitof.calibration.Calibration` (checked against the sweep
        and applied whole: leak, gain and delay maps, thermal drift, h(f),
        harmonics; its full-sensor pixel maps are cropped to the window of a sweep
        captured through one, :attr:`Sweep.roi <mpitof.capture.reader.Sweep.roi>`),
        or a bare response ``h(f)`` in the sweep's frequency order.
    harmonics : {"auto", "on", "off"}
        Harmonic atoms: ``auto`` uses them when the calibration measured them,
        ``on`` requires them (a calibration without them is refused), ``off``
        never.
    amplitudes : {"auto", "complex", "physical"}
        ``auto``: real non-negative amplitudes on calibrated data, complex ones
        otherwise.  ``physical`` without a calibration is refused: only
        calibrated phasors have a known phase at zero frequency.

    Raises
    ------
    SolverError
        If a choice is not one of its values, or asks for what the data cannot give.
    CalibrationError
        If the calibration does not belong to the sweep, or lacks what is asked for.
    """
    if harmonics not in HARMONIC_CHOICES:
        raise SolverError(f"harmonics must be one of {', '.join(HARMONIC_CHOICES)}, got {harmonics!r}")
    if amplitudes not in AMPLITUDE_CHOICES:
        raise SolverError(f"amplitudes must be one of {', '.join(AMPLITUDE_CHOICES)}, got {amplitudes!r}")
    from mpitof import solver

    if calibration is None:
        if harmonics == "on":
            raise SolverError(
                "harmonic correction needs a calibration with harmonic data: pass --calibration FILE "
                "(mpitof calibrate on a board whose firmware can shift its phase)"
            )
        if amplitudes == "physical":
            raise SolverError(
                "the physical amplitude model needs calibrated data: pass --calibration FILE, "
                "or use --amplitudes complex"
            )
        return SolverInputs(solver.phasors(sweep.raw), None, None, "complex", 1.0, None, {"calibration": ""})
    model = "complex" if amplitudes == "complex" else "physical"
    from mpitof.calibration import Calibration

    if not isinstance(calibration, Calibration):
        if harmonics == "on":
            raise SolverError("harmonic correction needs a calibration file, not a bare response h(f)")
        response = np.asarray(calibration)
        return SolverInputs(solver.phasors(sweep.raw), response, None, model, 1.0, None, {})
    from mpitof.calibration.correct import prepare

    prepared = prepare(sweep, calibration, harmonics={"auto": None, "on": True, "off": False}[harmonics])
    scale: Any = 1.0
    if prepared.gain is not None:  # the gain map as applied: cropped to a windowed sweep's pixels
        scale = 1.0 / prepared.gain
    attributes = dict(prepared.attributes)
    return SolverInputs(
        prepared.z, prepared.response, prepared.harmonics, model, scale, prepared.depth_offset_m, attributes
    )


def decompose_sweep(
    sweep: Sweep,
    *,
    max_components: int = 3,
    method: str = "auto",
    noise_sigma: float | None = None,
    calibration: Any = None,
    harmonics: str = "auto",
    amplitudes: str = "auto",
) -> tuple[Any, float]:
    """Decompose a loaded sweep; return ``(Decomposition, seconds)``.

    Saturated samples are excluded per pixel and frequency.  ``calibration``,
    ``harmonics`` and ``amplitudes`` are as for :func:`solver_inputs`; with a full
    calibration the returned depths already have each pixel's delay and the
    thermal drift taken out.  Without ``noise_sigma`` the noise of each pixel is
    estimated from its raw counts (:func:`mpitof.solver.estimate_noise_sigma`),
    which lets each pixel stop at the number of paths its signal supports.

    Raises
    ------
    SolverError
        If the sweep is incomplete or cannot be decomposed.
    CalibrationError
        If the calibration does not fit the sweep.
    """
    result, seconds, _ = _solve(
        sweep,
        max_components=max_components,
        method=method,
        noise_sigma=noise_sigma,
        calibration=calibration,
        harmonics=harmonics,
        amplitudes=amplitudes,
    )
    return result, seconds


def _solve(
    sweep: Sweep,
    *,
    max_components: int,
    method: str,
    noise_sigma: float | None,
    calibration: Any,
    harmonics: str,
    amplitudes: str,
    noise_fit: Any = None,
    workers: int | None = None,
) -> tuple[Any, float, SolverInputs]:
    """:func:`decompose_sweep`, also returning the solver's inputs.

    ``noise_fit`` (a :class:`mpitof.solver.phasors.NoiseFit`) is the noise fit of the
    whole sweep when ``sweep`` is a band of its rows: without ``noise_sigma`` each
    pixel's noise is then the whole sweep's estimate, not the band's.
    """
    from mpitof import solver

    if sweep.metadata.get("missing_indices"):
        missing = sweep.metadata["missing_indices"]
        raise SolverError(
            f"the sweep lacks {len(missing)} planned frequencies (e.g. n={missing[0]}); "
            "finish it with mpitof capture --resume FILE first"
        )
    inputs = solver_inputs(sweep, calibration, harmonics=harmonics, amplitudes=amplitudes)
    mask = solver.saturation_mask(sweep.raw)
    start = time.perf_counter()
    sigma: Any = noise_sigma
    if sigma is None and noise_fit is not None:
        from mpitof.solver.phasors import noise_samples

        sigma = noise_fit.sigma(noise_samples(sweep.raw, mask=mask)) * inputs.noise_scale
    elif sigma is None:
        sigma = solver.estimate_noise_sigma(sweep.raw, mask=mask) * inputs.noise_scale
    result = solver.decompose(
        inputs.z,
        sweep.frequency_hz,
        max_components,
        method=method,
        noise_sigma=sigma,
        calibration=inputs.response,
        mask=mask if mask.any() else None,
        harmonics=inputs.harmonics,
        amplitudes=inputs.amplitudes,
        workers=workers,
    )
    if inputs.depth_offset_m is not None:
        depth = np.asarray(result.depth, dtype=np.float64) - inputs.depth_offset_m[..., None]
        result = dataclasses.replace(result, depth=depth.astype(np.asarray(result.depth).dtype))
    return result, time.perf_counter() - start, inputs


def _rewrite_bytes(path: Path, sweep: Sweep | tuple[int, int], max_components: int) -> int:
    """Room a solved copy of ``path`` needs beside it: the file, plus the
    decomposition uncompressed (three (K, H, W) float32 maps, two (H, W) ones).
    ``sweep`` may be the frames' (H, W) instead."""
    if isinstance(sweep, tuple):
        height, width = sweep
    else:
        height, width = sweep.raw.shape[2:] if sweep.raw.ndim == 4 else (0, 0)
    return int(path.stat().st_size + (3 * max(int(max_components), 1) + 2) * 4 * height * width)


def decompose_file(
    path: str | Path,
    *,
    max_components: int = 3,
    method: str = "auto",
    noise_sigma: float | None = None,
    calibration: Any = None,
    harmonics: str = "auto",
    amplitudes: str = "auto",
    attributes: dict[str, Any] | None = None,
    workers: int | None = None,
    record: dict[str, np.ndarray] | None = None,
) -> SolveSummary:
    """Decompose the sweep in ``path`` and write ``/entry/decomposition`` into it.

    Parameters
    ----------
    calibration : path-like or Calibration, optional
        A calibration file (``mpitof calibrate``) or a loaded
        :class:`~mpitof.calibration.Calibration`.  It is checked against the sweep
        (same board serial number, every frequency calibrated, the frame size and
        bucket count of its maps) and applied (:func:`solver_inputs`);
        ``/entry/decomposition`` records which one was used and how.
    harmonics, amplitudes : str, optional
        The solver's model, as for :func:`solver_inputs` (default ``auto``: harmonic
        atoms and real non-negative amplitudes when the calibration supports them).
    attributes : dict, optional
        More attributes of ``/entry/decomposition`` (e.g. a batch's ``fingerprint``).
    workers : int, optional
        The solver's worker threads (:func:`mpitof.solver.decompose`; default: the
        CPU count, at most 2).  A batch runs one per worker process.
    record : dict, optional
        Filled with the arrays written (``depth``, ``amplitude``, ``depth_std``
        (K, H, W), ``count``, ...; :func:`decomposition_record`), for a caller that
        needs them without reading the file back.

    Returns
    -------
    SolveSummary
        Median depth and pixel count for each component.

    Raises
    ------
    StorageError
        If the file cannot be read, or cannot be rewritten (read-only file system,
        directory not writable, too little free space): checked before solving.
    CalibrationError
        If the calibration cannot be read or belongs to another board or
        frequency set.
    SolverError
        If the model asked for needs what the data lacks.
    """
    sweep = load_sweep(path)
    check_can_create(Path(path), needed_bytes=_rewrite_bytes(Path(path), sweep, max_components))
    cal: Any = None
    if calibration is not None:
        from mpitof.calibration import Calibration, load_calibration

        cal = calibration if isinstance(calibration, Calibration) else load_calibration(calibration)
    result, seconds, inputs = _solve(
        sweep,
        max_components=max_components,
        method=method,
        noise_sigma=noise_sigma,
        calibration=cal,
        harmonics=harmonics,
        amplitudes=amplitudes,
        workers=workers,
    )
    arrays, attrs = decomposition_record(
        result, inputs, method=method, max_components=max_components, seconds=seconds, attributes=attributes
    )
    with critical_section():  # a Ctrl-C waits until the file is whole again
        write_decomposition(path, arrays, attrs)
    if record is not None:
        record.update(arrays)
    return solve_summary(path, arrays, attrs)


def decomposition_record(
    result: Any,
    inputs: SolverInputs,
    *,
    method: str,
    max_components: int,
    seconds: float,
    attributes: dict[str, Any] | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The arrays and attributes that :func:`decompose_file` writes to ``/entry/decomposition``.

    Parameters
    ----------
    result : Decomposition
        Of the whole sweep, depths already less each pixel's offset.
    inputs : SolverInputs
        What the solver was given (its calibration attributes and model).
    method, max_components : as given to the solver
    seconds : float
        The solve's time.
    attributes : dict, optional
        More attributes (e.g. a batch's ``fingerprint``).

    Returns
    -------
    arrays : dict of ndarray
        ``depth``, ``amplitude``, ``depth_std`` (K, H, W); ``count``, ``residual``,
        ``misfit`` (H, W), as the file stores them.
    attrs : dict
    """
    calibration_attrs = dict(inputs.attributes)
    calibration_attrs["harmonics"] = inputs.harmonics is not None
    calibration_attrs["amplitude_model"] = inputs.amplitudes
    arrays = {
        "depth": np.moveaxis(np.asarray(result.depth), -1, 0),
        "amplitude": np.moveaxis(np.asarray(result.amplitude), -1, 0),
        "count": np.asarray(result.count),
        "depth_std": np.moveaxis(np.asarray(result.depth_std), -1, 0),
        "residual": np.asarray(result.residual),
        "misfit": np.asarray(result.misfit),
    }
    sigma = np.asarray(result.noise_sigma, dtype=float)
    attrs: dict[str, Any] = {
        "method": method,
        "max_components": int(max_components),
        "noise_sigma": float(np.median(sigma)),
        "solve_time_s": float(seconds),
        **calibration_attrs,
        **(attributes or {}),
    }
    return arrays, attrs


def solve_summary(path: str | Path, arrays: dict[str, np.ndarray], attrs: dict[str, Any]) -> SolveSummary:
    """The :class:`SolveSummary` of a :func:`decomposition_record` written to ``path``."""
    depth = np.moveaxis(arrays["depth"], 0, -1)
    amplitude = np.moveaxis(arrays["amplitude"], 0, -1)
    count = arrays["count"]
    values, counts = np.unique(count, return_counts=True)
    return SolveSummary(
        path=Path(path),
        method=str(attrs["method"]),
        max_components=int(attrs["max_components"]),
        solve_time_s=float(attrs["solve_time_s"]),
        components=summarise(depth, amplitude, count),
        count_histogram={int(v): int(c) for v, c in zip(values, counts, strict=False)},
        calibration=str(attrs.get("calibration", "")),
    )
