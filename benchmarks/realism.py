"""What the whole chain does on the realistic emulated board, calibrated and modelled.

    python benchmarks/realism.py [--frequencies 77] [--seed 1] [--phase-steps 32] [--repeat 3]

Everything runs on the default board, ``model=real`` (``docs/urls.md``): square
drive and reference (ghost copies of every path at -3x and +5x its phase), a
per-pixel delay map, gain, offset and tap mismatch, the delay's thermal drift and
the ADC's bend near full scale.  The chain is the one a lab runs: a phase-step
calibration of the flat target at 2 m (``mpitof calibrate``), then sweeps through
the driver, corrected by ``mpitof.capture.decompose.solver_inputs`` and
decomposed.  Only this script reads the board's hidden truth, to score it.

It prints, in one run:

* **calibration:** each harmonic coefficient's largest error at any frequency
  against the board's hidden one (goal 0.005 of the fundamental), the delay map's
  rms error (goal 2 mm) and the temperature coefficient against the hidden one;
* **ghost rate:** a flat wall at 2.7 m (another seed and distance than the
  calibration), K = 5: pixels with more than one path, with h and the maps
  applied but no harmonic correction, the same sampled with 8 buckets, and
  calibrated and modelled (harmonic atoms, physical amplitudes; goal 1 %);
* **accuracy:** the same wall, one path per pixel: depth RMSE over the rms of
  the reported ``depth_std`` (the bound of the model in use, goal 1.2x), for the
  complex and the physical model, and the physical RMSE over the complex one
  (goal 0.6x), at 47 ms and at 5 ms;
* **the paper scene:** each layer's median against the scene (goal 1 cm) and
  the counts 3 left / 2 right (goal 99 %);
* **cost:** the paper frame solved with today's atoms (fundamental, complex)
  against harmonic atoms with physical amplitudes, the best of ``--repeat``
  interleaved runs, one worker each, and the ratio (goal 1.5x);
* **scenes that are not K-sparse or not static** (``edges``, ``moving``,
  ``corner``; K = 3): what the solver returns and the fraction the misfit flag
  marks.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

import mpitof
from mpitof import solver
from mpitof.calibration import calibrate_phase_steps
from mpitof.calibration.capture import capture_calibration
from mpitof.calibration.correct import prepare
from mpitof.capture.decompose import solver_inputs
from mpitof.capture.sweep import run_sweep
from mpitof.constants import SPEED_OF_LIGHT_M_S
from mpitof.emulator import make_board
from mpitof.emulator.fixed_pattern import FixedPattern
from mpitof.emulator.response import SystemResponse
from mpitof.emulator.scene import Scene
from mpitof.emulator.waveform import CorrelationWaveform

SERIAL = "EMU-00000001"  # the emulator's default serial number
T_US = 47_000.0
HEIGHT, WIDTH = 120, 160


def capture(url: str, indices: list[int], t_us: float = T_US, *, buckets: int | None = None):
    with mpitof.open_camera(url) as camera:
        return run_sweep(camera, indices, t_us, buckets=buckets)


def solve(sweep, calibration, k: int, *, harmonics: str = "auto", amplitudes: str = "auto", workers: int | None = None):
    """The pipeline's solve (as ``decompose_file``): returns (result, depth with the offsets removed, seconds)."""
    inputs = solver_inputs(sweep, calibration, harmonics=harmonics, amplitudes=amplitudes)
    mask = solver.saturation_mask(sweep.raw)
    sigma = solver.estimate_noise_sigma(sweep.raw, mask=mask) * inputs.noise_scale
    start = time.perf_counter()
    result = solver.decompose(
        inputs.z, sweep.frequency_hz, k, noise_sigma=sigma, calibration=inputs.response,
        mask=mask if mask.any() else None, harmonics=inputs.harmonics, amplitudes=inputs.amplitudes,
        workers=workers,
    )
    seconds = time.perf_counter() - start
    depth = np.asarray(result.depth, dtype=np.float64)
    if inputs.depth_offset_m is not None:
        depth = depth - inputs.depth_offset_m[..., None]
    return result, depth, seconds


def hidden_coefficients(cal) -> np.ndarray:
    """(F, M) b_s(f) the calibration should find, from the board's hidden truth.

    Harmonic m of the board carries ``c_m |h| rot^m`` with ``rot`` the phase of the
    board's response, here with the mean pixel delay and its drift at the
    calibration's temperature that the calibrated h holds; relative to the
    fundamental the fold gives ``rot^(s-1) c_m`` (s = +m) or ``rot^(s-1) conj(c_m)``
    (s = -m).
    """
    f = cal.frequency_hz
    pattern = FixedPattern.for_board(SERIAL, HEIGHT, WIDTH)
    bulk = float(np.mean(pattern.delay_at(cal.temperature_c)))
    h = SystemResponse.for_board(SERIAL).h(f) * np.exp(1j * 4 * math.pi * f * bulk / SPEED_OF_LIGHT_M_S)
    rot = h / np.abs(h)
    wave = CorrelationWaveform.for_board(SERIAL, "square")
    c, m_all = wave.coefficients(f), wave.harmonics()
    out = np.zeros((f.size, cal.harmonics.orders.size), dtype=np.complex128)
    for j, s in enumerate(cal.harmonics.orders):
        col = c[:, int(np.flatnonzero(m_all == abs(int(s)))[0])]
        out[:, j] = rot ** (int(s) - 1) * (col if s > 0 else np.conj(col))
    return out


def report_calibration(cal, seconds: float) -> None:
    truth = hidden_coefficients(cal)
    error = np.abs(cal.harmonics.coefficients - truth).max(axis=0)
    pattern = FixedPattern.for_board(SERIAL, HEIGHT, WIDTH)
    true_map = pattern.delay_m - np.mean(pattern.delay_m)
    map_error = cal.pixel_maps.delay_m - (true_map - np.mean(true_map - cal.pixel_maps.delay_m))
    print(f"calibration ({seconds:.1f} s): {cal.describe()}")
    print("  harmonic coefficient, largest |error| at any frequency (goal 0.005):")
    print("   " + "  ".join(f"s={int(s):+d}: {e:.5f}" for s, e in zip(cal.harmonics.orders, error, strict=True)))
    print(
        f"  delay map: hidden {1e3 * float(np.std(true_map)):.2f} mm rms, recovered to "
        f"{1e3 * float(np.sqrt(np.mean(map_error**2))):.3f} mm rms (goal 2 mm)"
    )
    measured = "measured" if cal.thermal_measured else "NOT measured"
    print(
        f"  temperature coefficient: {1e3 * cal.thermal_coefficient_m_per_c:.3f} mm/C ({measured}), "
        f"hidden {1e3 * pattern.delay_temperature_coefficient_m_per_c:.3f} mm/C"
    )


def ghost_and_accuracy(cal, indices: list[int], seed: int) -> None:
    distance = 2.7
    url = f"emulator://flat?distance_m={distance}&seed={seed + 1}"
    wall = capture(url, indices)
    rows = []
    r, _, _ = solve(wall, cal, 5, harmonics="off", amplitudes="complex")
    rows.append(("h and maps, no harmonic correction", np.asarray(r.count)))
    wall8 = capture(url, indices, buckets=8)
    prepared = prepare(wall8, cal, harmonics=False, pixel_maps=False)
    sigma8 = solver.estimate_noise_sigma(wall8.raw)
    r8 = solver.decompose(prepared.z, wall8.frequency_hz, 5, noise_sigma=sigma8, calibration=prepared.response)
    rows.append(("8 buckets, h only, no harmonic correction", np.asarray(r8.count)))
    r, _, _ = solve(wall, cal, 5)
    rows.append(("calibrated and modelled (harmonics, physical)", np.asarray(r.count)))
    print(f"\nghost rate: flat wall at {distance} m, {wall.raw.shape[2] * wall.raw.shape[3]} pixels, K = 5 (goal <= 1 %)")
    for name, count in rows:
        hist = np.bincount(count.ravel(), minlength=6)[:6].tolist()
        print(f"  {name:<48s} {100 * float(np.mean(count > 1)):6.2f} %   paths 0..5 {hist}")

    print("\naccuracy: the same wall, K = 1; RMSE over the rms of depth_std (the model's bound)")
    print("  integration  model     RMSE [mm]  bound [mm]  ratio (goal 1.2)  physical/complex (goal 0.6)")
    for t_us in (T_US, 5_000.0):
        sweep = wall if t_us == T_US else capture(url, indices, t_us)
        rmse = {}
        for model in ("complex", "physical"):
            r, depth, _ = solve(sweep, cal, 1, amplitudes=model)
            ok = np.asarray(r.count) == 1
            err = depth[..., 0][ok] - distance
            rmse[model] = float(np.sqrt(np.mean(err**2)))
            bound = float(np.sqrt(np.mean(np.asarray(r.depth_std)[..., 0][ok] ** 2)))
            ratio = "" if model == "complex" else f"{rmse['physical'] / rmse['complex']:.3f}"
            print(
                f"  {t_us / 1000:8.0f} ms  {model:8s}  {1e3 * rmse[model]:9.3f}  {1e3 * bound:10.3f}  "
                f"{rmse[model] / bound:8.3f}          {ratio}"
            )


def paper_and_cost(cal, indices: list[int], seed: int, repeat: int) -> None:
    sweep = capture(f"emulator://paper?seed={seed}", indices)
    r, depth, _ = solve(sweep, cal, 3)
    count = np.asarray(r.count)
    scene = Scene.load("paper")
    half = WIDTH // 2
    left, right = float(np.mean(count[:, :half] == 3)), float(np.mean(count[:, half:] == 2))
    print(f"\nthe paper scene, calibrated and modelled, K = 3: counts 3 left {100 * left:.2f} %, 2 right {100 * right:.2f} % (goal 99 %)")
    for layer in sorted(scene.layers, key=lambda x: x.depth_m):
        near = np.abs(depth - layer.depth_m) < 0.5
        found = depth[near]
        print(
            f"  {layer.name:<11s} scene {layer.depth_m:.3f} m: median {np.median(found):.4f} m "
            f"({1e3 * (np.median(found) - layer.depth_m):+.2f} mm), within 1 cm in "
            f"{100 * float(np.mean(np.abs(found - layer.depth_m) < 0.01)):.2f} % of {found.size} returns"
        )
    today, modelled = math.inf, math.inf
    for _ in range(repeat):
        _, _, s = solve(sweep, cal, 3, harmonics="off", amplitudes="complex", workers=1)
        today = min(today, s)
        _, _, s = solve(sweep, cal, 3, workers=1)
        modelled = min(modelled, s)
    print(
        f"cost, the same frame, one worker, best of {repeat}: today's atoms {today:.3f} s, "
        f"harmonic atoms + physical {modelled:.3f} s, ratio {modelled / today:.2f}x (goal 1.5x)"
    )


def scenes(cal, indices: list[int], seed: int) -> None:
    print("\nscenes that are not K-sparse or not static, calibrated and modelled, K = 3")
    # edges: mixed pixels on the box's outline
    sweep = capture(f"emulator://edges?seed={seed}", indices)
    r, depth, _ = solve(sweep, cal, 3)
    sensor = make_board("edges", {"seed": str(seed)}).sensor
    _, gamma = sensor.true_components()
    mixed = (gamma > 0).sum(axis=-1) == 2
    count, misfit = np.asarray(r.count), np.asarray(r.misfit)
    both = mixed & (count == 2) & (np.abs(depth[..., 0] - 1.2) < 0.01) & (np.abs(depth[..., 1] - 3.0) < 0.01)
    print(
        f"  edges: {int(mixed.sum())} mixed pixels, {100 * float(np.mean(count[mixed] == 2)):.1f} % get 2 paths, "
        f"{100 * float(np.mean(both[mixed])):.1f} % both within 1 cm; pure pixels with 1 path "
        f"{100 * float(np.mean(count[~mixed] == 1)):.1f} %; misfit: mixed {100 * float(np.mean(misfit[mixed])):.1f} %, "
        f"pure {100 * float(np.mean(misfit[~mixed])):.1f} %"
    )
    # moving: the right half walks away at 0.25 m/s
    sweep = capture(f"emulator://moving?seed={seed}", indices)
    r, depth, _ = solve(sweep, cal, 3)
    count, misfit = np.asarray(r.count), np.asarray(r.misfit)
    right = np.zeros(count.shape, dtype=bool)
    right[:, WIDTH // 2 :] = True
    strongest = np.take_along_axis(depth, np.nanargmax(np.nan_to_num(np.asarray(r.amplitude), nan=-1.0), axis=-1)[..., None], -1)[..., 0]
    span = 0.25 * float(np.ptp(np.asarray(sweep.timestamp_s)))
    print(
        f"  moving: right half paths 0..3 {np.bincount(count[right], minlength=4)[:4].tolist()}, strongest path's "
        f"median {np.nanmedian(strongest[right]):.3f} m (the board moves {span:.2f} m during the sweep); misfit: "
        f"right {100 * float(np.mean(misfit[right])):.1f} %, still left {100 * float(np.mean(misfit[~right])):.1f} %"
    )
    # corner: direct return plus a continuous spread of interreflections
    sweep = capture(f"emulator://corner?seed={seed}", indices)
    sensor = make_board("corner", {"seed": str(seed)}).sensor
    direct = np.nanmin(sensor.true_components()[0], axis=-1)
    for k in (1, 3):
        r, depth, _ = solve(sweep, cal, k)
        count, misfit = np.asarray(r.count), np.asarray(r.misfit)
        err = np.abs(depth[..., 0] - direct)
        print(
            f"  corner, K = {k}: paths 0..3 {np.bincount(count.ravel(), minlength=4)[:4].tolist()}; nearest path "
            f"within 1 cm of the direct return {100 * float(np.mean(err < 0.01)):.1f} % (median error "
            f"{1e3 * float(np.nanmedian(err)):.1f} mm); misfit {100 * float(np.mean(misfit)):.1f} %"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frequencies", type=int, default=77)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--phase-steps", type=int, default=32)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    indices = list(range(1, args.frequencies + 1))

    start = time.perf_counter()
    frames = capture_calibration(
        f"emulator://flat?distance_m=2&seed={args.seed}", indices, T_US, phase_steps=args.phase_steps
    )
    cal, _ = calibrate_phase_steps(frames, 2.0)
    report_calibration(cal, time.perf_counter() - start)
    ghost_and_accuracy(cal, indices, args.seed)
    paper_and_cost(cal, indices, args.seed, args.repeat)
    scenes(cal, indices, args.seed)


if __name__ == "__main__":
    main()
