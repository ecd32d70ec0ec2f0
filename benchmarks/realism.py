"""How the solver fares on an emulated board that is as unkind as the real camera.

    python benchmarks/realism.py [--pixels 2000] [--frequencies 77] [--seed 1]

Ghost rate: a flat wall at 2 m, one path per pixel, captured through the driver
from ``emulator://flat?correlation=...`` over frequency indices 1..F, decomposed
by today's solver (``max_components=5``, the emulator's own per-pixel noise level)
after dividing out the board's hidden system response (read here only to stand in
for a perfect calibration, so that what remains is the correlation waveform).  It
prints the fraction of pixels with more than one path for ``correlation=square``
(the band-limited triangle: 4-bucket sampling folds harmonic 3 in at -3x and 5 at
+5x the path's phase) and for ``correlation=sine`` (the ideal sinusoid), in one
run, beside the board's hidden harmonic coefficients at a few frequencies, and
the square wall sampled with 8 buckets (only 7, 9, ... alias; outside the wire
protocol, so from the sensor's mean counts plus Gaussian noise).

Scenes that are not K-sparse or not static (ideal sinusoid, full 160 x 120 frame,
``max_components=3``, hidden h divided out): ``edges`` (mixed pixels on a box's
outline: two returns each), ``moving`` (a board walking away at 0.25 m/s over
the right half) and ``corner`` (each pixel's direct return plus a continuous
spread of interreflections).  It prints what the solver returns there, and the fraction of
pixels whose residual exceeds the 99.9 % quantile of the noise alone (what a
"no K-path model fits" flag would mark; the solver has no such flag yet).
"""

from __future__ import annotations

import argparse
import math
import time
import warnings

import numpy as np

from mpitof.calibration.capture import capture_target
from mpitof.constants import BASE_FREQUENCY_HZ
from mpitof.emulator import make_board
from mpitof.emulator.response import SystemResponse
from mpitof.emulator.sensor import SensorModel
from mpitof.emulator.waveform import CorrelationWaveform, bucket_phasor
from mpitof.solver import decompose, phasors

SERIAL = "EMU-00000001"  # the emulator's default serial number
T_US = 47_000.0


def ghost_rate(correlation: str, pixels: int, frequencies: int, seed: int) -> dict:
    width = 40
    height = max(1, math.ceil(pixels / width))
    query = f"seed={seed}&distance_m=2&width={width}&height={height}&correlation={correlation}"
    indices = list(range(1, frequencies + 1))
    t = time.perf_counter()
    sweep = capture_target(f"emulator://flat?{query}", indices, T_US)
    capture_s = time.perf_counter() - t
    z = phasors(sweep.raw)
    # The emulator's own noise: E|n|^2 = 2 sigma^2 of each phasor component.
    sensor = make_board("flat", dict(p.split("=") for p in query.split("&"))).sensor
    sigma = math.sqrt(2.0) * sensor.noise_sigma(sweep.frequency_hz[0], T_US)
    truth = SystemResponse.for_board(SERIAL).h(sweep.frequency_hz)
    t = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = decompose(z, sweep.frequency_hz, max_components=5, noise_sigma=sigma, calibration=truth)
    solve_s = time.perf_counter() - t
    count = np.asarray(result.count).ravel()
    return {
        "pixels": count.size,
        "ghost": float(np.mean(count > 1)),
        "histogram": np.bincount(count, minlength=6)[:6],
        "sigma": float(np.median(sigma)),
        "capture_s": capture_s,
        "solve_s": solve_s,
        "warnings": sorted({type(w.message).__name__ + ": " + str(w.message)[:60] for w in caught}),
    }


def ghost_rate_eight_buckets(pixels: int, frequencies: int, seed: int) -> dict:
    """The same wall sampled with 8 buckets: mean counts plus complex Gaussian noise.

    The wire protocol carries 4 buckets, so this takes the sensor's noise-free
    8-bucket means and adds noise of the 4-bucket phasor's level (the same
    exposure split over twice the buckets), seeded by ``seed``.
    """
    width = 40
    height = max(1, math.ceil(pixels / width))
    options = {"seed": str(seed), "distance_m": "2", "width": str(width), "height": str(height)}
    sensor = make_board("flat", {**options, "correlation": "square"}).sensor
    f = np.arange(1, frequencies + 1) * BASE_FREQUENCY_HZ
    z = np.stack([bucket_phasor(sensor.expected_counts(fr, T_US, n_buckets=8)) for fr in f], axis=-1)
    sigma = math.sqrt(2.0) * sensor.noise_sigma(f[0], T_US)
    rng = np.random.default_rng(seed)
    z = z + (sigma[..., None] / math.sqrt(2.0)) * (
        rng.standard_normal(z.shape) + 1j * rng.standard_normal(z.shape)
    )
    truth = SystemResponse.for_board(SERIAL).h(f)
    result = decompose(z, f, max_components=5, noise_sigma=sigma, calibration=truth)
    count = np.asarray(result.count).ravel()
    return {"pixels": count.size, "ghost": float(np.mean(count > 1)), "histogram": np.bincount(count, minlength=6)[:6]}


def scene_report(scene: str, seed: int, frequencies: int) -> dict:
    """Capture ``scene`` through the driver (the board's clock moves moving layers),
    decompose it with the hidden response divided out, and summarise by region."""
    from scipy.stats import chi2

    indices = list(range(1, frequencies + 1))
    sweep = capture_target(f"emulator://{scene}?seed={seed}", indices, T_US)
    z = phasors(sweep.raw)
    sensor = SensorModel(scene, seed=seed)
    sigma = math.sqrt(2.0) * sensor.noise_sigma(sweep.frequency_hz[0], T_US)
    truth = SystemResponse.for_board(SERIAL).h(sweep.frequency_hz)
    result = decompose(z, sweep.frequency_hz, max_components=3, noise_sigma=sigma, calibration=truth)
    # Residual of a perfect fit: sigma^2 / 2 times chi-square with 2F degrees of freedom
    # (E|n|^2 = sigma^2; the fit's own parameters only lower it, so the test is conservative).
    dof = 2 * len(indices)
    limit = chi2.ppf(0.999, dof) * sigma**2 / 2.0  # residuals are in the units of the raw z
    misfit = np.asarray(result.residual) > limit
    return {"result": result, "misfit": misfit, "sensor": sensor, "sweep": sweep}


def print_scenes(seed: int, frequencies: int) -> None:
    print(f"\nscenes that are not K-sparse or not static: sine, 160 x 120, {frequencies} frequencies, K <= 3")
    r = scene_report("edges", seed, frequencies)
    res, sensor = r["result"], r["sensor"]
    _, gamma = sensor.true_components()
    mixed = (gamma > 0).sum(axis=-1) == 2
    count = np.asarray(res.count)
    depth = np.asarray(res.depth)
    two_right = mixed & (count == 2) & (np.abs(depth[..., 0] - 1.2) < 0.01) & (np.abs(depth[..., 1] - 3.0) < 0.01)
    print(
        f"edges: {int(mixed.sum())} mixed pixels; {100 * np.mean(count[mixed] == 2):.1f}% get 2 paths, "
        f"{100 * np.mean(two_right[mixed]):.1f}% both within 1 cm (box 1.20 m, wall 3.00 m); "
        f"pure pixels with 1 path: {100 * np.mean(count[~mixed] == 1):.1f}%; "
        f"misfit (residual past the noise's 99.9%): mixed {100 * np.mean(r['misfit'][mixed]):.1f}%, "
        f"pure {100 * np.mean(r['misfit'][~mixed]):.1f}%"
    )
    r = scene_report("moving", seed, frequencies)
    res, sweep = r["result"], r["sweep"]
    count = np.asarray(res.count)
    near = np.asarray(res.depth)[..., 0]
    right = np.zeros(count.shape, dtype=bool)
    right[:, count.shape[1] // 2 :] = True
    times = np.asarray(sweep.timestamp_s) if hasattr(sweep, "timestamp_s") else None
    span = "" if times is None else f" (board moves {0.25 * (times.max() - times.min()):.2f} m during the sweep)"
    hist = np.bincount(count[right].ravel(), minlength=4)[:4].tolist()
    print(
        f"moving: right half paths 0..3 {hist}, nearest depth median {np.nanmedian(near[right]):.3f} m{span}; "
        f"misfit: right {100 * np.mean(r['misfit'][right]):.1f}%, still left half {100 * np.mean(r['misfit'][~right]):.1f}%"
    )
    r = scene_report("corner", seed, frequencies)
    res, sensor = r["result"], r["sensor"]
    direct, _ = sensor.true_components()
    direct = np.nanmin(direct, axis=-1)
    count = np.asarray(res.count)
    near = np.asarray(res.depth)[..., 0]
    err = np.abs(near - direct)
    middle = np.zeros(count.shape, dtype=bool)
    middle[:, 60:100] = True  # the strips nearest the edge (interreflection 0.27-0.36)
    hist = np.bincount(count.ravel(), minlength=4)[:4].tolist()
    print(
        f"corner: paths 0..3 {hist}; nearest path within 1 cm of the direct return: "
        f"{100 * np.mean(err < 0.01):.1f}% (near the edge {100 * np.mean(err[middle] < 0.01):.1f}%), "
        f"median error {1000 * np.nanmedian(err):.1f} mm; misfit {100 * np.mean(r['misfit']):.1f}%"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pixels", type=int, default=2000)
    parser.add_argument("--frequencies", type=int, default=77)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()

    waveform = CorrelationWaveform.for_board(SERIAL, "square")
    print(f"board {SERIAL}: band-limit corner {waveform.band_limit_corner_hz / 1e6:.1f} MHz (hidden)")
    print("hidden |c_m / c_1| at f [MHz]:   m=3     m=5     m=7")
    for n in (1, 20, 40, 77):
        f = n * BASE_FREQUENCY_HZ
        c = np.abs(waveform.coefficients(f))
        print(f"  {f / 1e6:6.2f}                    {c[1]:.4f}  {c[2]:.4f}  {c[3]:.4f}")
    print(
        f"\nflat wall at 2 m, {args.frequencies} frequencies, max_components=5, "
        "noise_sigma = the emulator's, hidden h divided out"
    )
    print("correlation  pixels  ghost rate  paths 0..5                 sigma  capture[s] solve[s]")
    for correlation in ("square", "sine"):
        r = ghost_rate(correlation, args.pixels, args.frequencies, args.seed)
        hist = " ".join(f"{v:4d}" for v in r["histogram"])
        print(
            f"{correlation:11s}  {r['pixels']:6d}  {100 * r['ghost']:9.1f}%  {hist}  "
            f"{r['sigma']:6.1f}  {r['capture_s']:9.2f} {r['solve_s']:8.2f}"
        )
        for w in r["warnings"]:
            print(f"    warning: {w}")
    r = ghost_rate_eight_buckets(args.pixels, args.frequencies, args.seed)
    hist = " ".join(f"{v:4d}" for v in r["histogram"])
    print(f"square, 8 buckets (mean counts + Gaussian noise): {100 * r['ghost']:.1f}%  {hist}")
    print_scenes(args.seed, args.frequencies)


if __name__ == "__main__":
    main()
