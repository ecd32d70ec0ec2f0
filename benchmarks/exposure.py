"""Auto-exposure on a scene with a bright retro-reflective patch, against a fixed 47 ms.

    python benchmarks/exposure.py [--quick] [--frequencies 77] [--seed 1] [--phase-steps 32] [--json]

Everything runs on the default board, ``model=real`` (``docs/urls.md``), full
frame.  The board is first calibrated as a lab does it (``mpitof calibrate``:
phase steps on the flat target at 2 m, at 47 ms; ``--quick``: 16 instead of 32).  Then, in the same run, the
``retro`` scene (``configs/scenes/retro.toml``: a diffuse wall at 3.00 m, a
retro-reflective patch 4x as bright at 2.95 m over 8 % of the field) is swept at
the paper's fixed 47 ms and with auto-exposure (``mpitof capture -t auto``), and
each sweep is decomposed calibrated (K = 3, harmonic atoms, physical amplitudes;
saturated samples left out, as ``mpitof capture`` does).  Only this script reads
the scene's truth, to score them.

For each sweep it gives:

* frames saturated at the 99.9th percentile of every pixel's brightest bucket,
  and pixels with a bucket at full scale in any frame;
* the integration time, and for auto-exposure the pre-exposure's cost: frames,
  their exposure time and the host time it took;
* depth error of the strongest path against the truth on the patch and on the
  wall: RMSE and median |error| over the pixels where a path was found, and the
  share of the region's pixels where none was.

:func:`measure` returns the figures as a dict; ``--json`` prints it.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

import mpitof
from mpitof import solver
from mpitof.calibration import calibrate_phase_steps
from mpitof.calibration.capture import capture_calibration
from mpitof.capture.decompose import solver_inputs
from mpitof.capture.exposure import auto_exposure, saturated_frames
from mpitof.capture.sweep import run_sweep
from mpitof.emulator import make_board

FIXED_US = 47_000.0
FULL_SCALE = 65535


def _solve(sweep, calibration) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, K) depth with the calibration's offsets removed, and (H, W, K) amplitude."""
    inputs = solver_inputs(sweep, calibration, harmonics="auto", amplitudes="auto")
    mask = solver.saturation_mask(sweep.raw)
    sigma = solver.estimate_noise_sigma(sweep.raw, mask=mask) * inputs.noise_scale
    result = solver.decompose(
        inputs.z, sweep.frequency_hz, 3, noise_sigma=sigma, calibration=inputs.response,
        mask=mask if mask.any() else None, harmonics=inputs.harmonics, amplitudes=inputs.amplitudes,
    )
    depth = np.asarray(result.depth, dtype=np.float64)
    if inputs.depth_offset_m is not None:
        depth = depth - inputs.depth_offset_m[..., None]
    return depth, np.asarray(result.amplitude)


def _strongest(depth: np.ndarray, amplitude: np.ndarray) -> np.ndarray:
    """(H, W) depth of each pixel's strongest path, NaN where none was found."""
    weight = np.where(np.isfinite(depth), np.abs(np.nan_to_num(amplitude)), -1.0)
    best = np.argmax(weight, axis=-1)
    return np.take_along_axis(depth, best[..., None], axis=-1)[..., 0]


def _region_error(found: np.ndarray, truth: np.ndarray, region: np.ndarray) -> dict[str, float]:
    err = (found - truth)[region]
    ok = np.isfinite(err)
    return {
        "rmse_mm": float(1e3 * np.sqrt(np.mean(err[ok] ** 2))) if ok.any() else float("nan"),
        "median_abs_mm": float(1e3 * np.median(np.abs(err[ok]))) if ok.any() else float("nan"),
        "missing_fraction": float(1.0 - np.mean(ok)),
        "pixels": int(region.sum()),
    }


def _score(sweep, calibration, truth: np.ndarray, patch: np.ndarray) -> dict[str, Any]:
    raw = sweep.raw
    depth, amplitude = _solve(sweep, calibration)
    found = _strongest(depth, amplitude)
    return {
        "integration_time_us": float(sweep.integration_time_us[0]),
        "frames": int(raw.shape[0]),
        "saturated_frames": int(saturated_frames(raw, full_scale=FULL_SCALE).sum()),
        "saturated_pixels": int((raw >= FULL_SCALE).any(axis=(0, 1)).sum()),
        "brightest_frame_fraction": float(
            np.percentile(raw.max(axis=1).reshape(raw.shape[0], -1), 99.9, axis=1).max() / FULL_SCALE
        ),
        "patch": _region_error(found, truth, patch),
        "wall": _region_error(found, truth, ~patch),
    }


def measure(frequencies: int = 77, seed: int = 1, phase_steps: int = 32) -> dict[str, Any]:
    """Calibrate, then sweep ``retro`` at 47 ms and with auto-exposure; score both.

    Returns
    -------
    dict
        ``calibration_s``; ``fixed`` and ``auto`` (each: ``integration_time_us``,
        ``frames``, ``saturated_frames``, ``saturated_pixels``,
        ``brightest_frame_fraction``, and ``patch`` and ``wall`` with ``rmse_mm``,
        ``median_abs_mm``, ``missing_fraction`` and ``pixels``); ``pre_exposure``
        (``frames``, ``exposure_s``, ``host_s``, ``reason``).
    """
    indices = list(range(1, frequencies + 1))
    start = time.perf_counter()
    frames = capture_calibration(f"emulator://flat?distance_m=2&seed={seed}", indices, FIXED_US, phase_steps=phase_steps)
    calibration, _ = calibrate_phase_steps(frames, 2.0)
    calibration_s = time.perf_counter() - start

    url = f"emulator://retro?seed={seed + 1}"
    sensor = make_board("retro", {"seed": str(seed + 1)}).sensor
    true_depth, gamma = sensor.true_components()
    visible = np.argmax(gamma, axis=-1)
    truth = np.take_along_axis(true_depth, visible[..., None], axis=-1)[..., 0]
    patch = gamma[..., 0] > 0  # the patch is the nearer layer

    with mpitof.open_camera(url) as camera:
        fixed = run_sweep(camera, indices, FIXED_US)
        choice = auto_exposure(camera, indices)
        auto = run_sweep(camera, indices, choice.integration_time_us, auto_exposure=choice)
    return {
        "calibration_s": calibration_s,
        "fixed": _score(fixed, calibration, truth, patch),
        "auto": _score(auto, calibration, truth, patch),
        "pre_exposure": {
            "frames": choice.frames,
            "exposure_s": choice.exposure_s,
            "host_s": choice.elapsed_s,
            "times_us": [p.integration_time_us for p in choice.pre_exposures],
            "reason": choice.reason,
        },
    }


def print_figures(figures: dict[str, Any]) -> None:
    print(f"calibration (phase steps, flat target at 2 m): {figures['calibration_s']:.1f} s")
    pre = figures["pre_exposure"]
    print(
        f"pre-exposure: {pre['frames']} frames at {', '.join(f'{t:g}' for t in pre['times_us'])} us, "
        f"{1e3 * pre['exposure_s']:.2f} ms of exposure, {pre['host_s']:.3f} s on the host\n  {pre['reason']}"
    )
    print(
        f"\n{'retro, 77 frequencies':<22s} {'t (ms)':>7s} {'sat. frames':>11s} {'sat. pixels':>11s} "
        f"{'top p99.9':>9s}  {'patch RMSE / med / none':>25s}  {'wall RMSE / med / none':>25s}"
    )
    for name in ("fixed", "auto"):
        row = figures[name]

        def region(r: dict[str, float]) -> str:
            return f"{r['rmse_mm']:7.1f} / {r['median_abs_mm']:5.1f} mm / {100 * r['missing_fraction']:4.1f} %"

        label = "fixed 47 ms" if name == "fixed" else "auto-exposure"
        print(
            f"{label:<22s} {row['integration_time_us'] / 1e3:7.2f} {row['saturated_frames']:>6d} of {row['frames']:<2d} "
            f"{row['saturated_pixels']:>11d} {100 * row['brightest_frame_fraction']:8.1f}%  "
            f"{region(row['patch'])}  {region(row['wall'])}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frequencies", type=int, default=77)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--phase-steps", type=int, default=32)
    parser.add_argument("--quick", action="store_true", help="calibrate with 16 phase steps instead of 32")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args()
    figures = measure(args.frequencies, args.seed, 16 if args.quick else args.phase_steps)
    if args.json:
        print(json.dumps(figures, indent=2))
    else:
        print_figures(figures)


if __name__ == "__main__":
    main()
