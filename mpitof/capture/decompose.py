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


def decompose_sweep(
    sweep: Sweep,
    *,
    max_components: int = 3,
    method: str = "auto",
    noise_sigma: float | None = None,
    calibration: Any = None,
) -> tuple[Any, float]:
    """Decompose a loaded sweep; return ``(Decomposition, seconds)``.

    Saturated samples are excluded per pixel and frequency.  ``calibration`` is an
    (F,) complex response h(f) matching the sweep's frequencies, or None.  Without
    ``noise_sigma`` the noise of each pixel is estimated from its raw counts
    (:func:`mpitof.solver.estimate_noise_sigma`), which lets each pixel stop at the
    number of paths its signal supports.

    Raises
    ------
    SolverError
        If the sweep is incomplete or cannot be decomposed.
    """
    from mpitof import solver

    if sweep.metadata.get("missing_indices"):
        missing = sweep.metadata["missing_indices"]
        raise SolverError(
            f"the sweep lacks {len(missing)} planned frequencies (e.g. n={missing[0]}); "
            "finish it with mpitof capture --resume FILE first"
        )
    z = solver.phasors(sweep.raw)
    mask = solver.saturation_mask(sweep.raw)
    start = time.perf_counter()
    if noise_sigma is None:
        noise_sigma = solver.estimate_noise_sigma(sweep.raw, mask=mask)
    result = solver.decompose(
        z,
        sweep.frequency_hz,
        max_components,
        method=method,
        noise_sigma=noise_sigma,
        calibration=calibration,
        mask=mask if mask.any() else None,
    )
    return result, time.perf_counter() - start


def _rewrite_bytes(path: Path, sweep: Sweep, max_components: int) -> int:
    """Room a solved copy of ``path`` needs beside it: the file, plus the
    decomposition uncompressed (three (K, H, W) float32 maps, two (H, W) ones)."""
    height, width = sweep.raw.shape[2:] if sweep.raw.ndim == 4 else (0, 0)
    return int(path.stat().st_size + (3 * max(int(max_components), 1) + 2) * 4 * height * width)


def decompose_file(
    path: str | Path,
    *,
    max_components: int = 3,
    method: str = "auto",
    noise_sigma: float | None = None,
    calibration: Any = None,
) -> SolveSummary:
    """Decompose the sweep in ``path`` and write ``/entry/decomposition`` into it.

    Parameters
    ----------
    calibration : path-like or Calibration, optional
        A calibration file (``mpitof calibrate``) or a loaded
        :class:`~mpitof.calibration.Calibration`.  It is checked against the sweep
        (same board serial number, every frequency calibrated) and its h(f)
        divides the phasors; ``/entry/decomposition`` records which one was used.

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
    """
    sweep = load_sweep(path)
    check_can_create(Path(path), needed_bytes=_rewrite_bytes(Path(path), sweep, max_components))
    response = None
    calibration_attrs: dict[str, Any] = {"calibration": ""}
    if calibration is not None:
        from mpitof.calibration import Calibration, calibration_attributes, load_calibration, response_for_sweep

        cal = calibration if isinstance(calibration, Calibration) else load_calibration(calibration)
        response = response_for_sweep(
            cal,
            frequency_index=sweep.frequency_index,
            frequency_hz=sweep.frequency_hz,
            metadata=sweep.metadata,
        )
        calibration_attrs = calibration_attributes(cal, response)
    result, seconds = decompose_sweep(
        sweep,
        max_components=max_components,
        method=method,
        noise_sigma=noise_sigma,
        calibration=response,
    )
    depth = np.asarray(result.depth)
    amplitude = np.asarray(result.amplitude)
    count = np.asarray(result.count)
    arrays = {
        "depth": np.moveaxis(depth, -1, 0),
        "amplitude": np.moveaxis(amplitude, -1, 0),
        "count": count,
        "depth_std": np.moveaxis(np.asarray(result.depth_std), -1, 0),
        "residual": np.asarray(result.residual),
    }
    sigma = np.asarray(result.noise_sigma, dtype=float)
    attrs: dict[str, Any] = {
        "method": method,
        "max_components": int(max_components),
        "noise_sigma": float(np.median(sigma)),
        "solve_time_s": float(seconds),
        **calibration_attrs,
    }
    with critical_section():  # a Ctrl-C waits until the file is whole again
        write_decomposition(path, arrays, attrs)
    values, counts = np.unique(count, return_counts=True)
    return SolveSummary(
        path=Path(path),
        method=method,
        max_components=int(max_components),
        solve_time_s=float(seconds),
        components=summarise(depth, amplitude, count),
        count_histogram={int(v): int(c) for v, c in zip(values, counts, strict=False)},
        calibration=str(calibration_attrs.get("calibration", "")),
    )
