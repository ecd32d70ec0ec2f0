"""What the phase-step calibration recovers of a board's hidden errors.

    python benchmarks/calibration_phasestep.py [--width 160] [--height 120]
        [--frequencies 77] [--phase-steps 32] [--seed 0] [--warming 3.0]

Frames of the flat target at 2 m are rendered by the emulator's sensor (square
correlation, the board's system response) with the fixed pattern that
``tests/calibration_emulation.py`` emulates on the counts (a delay map of 3 cm rms
in 4 x 4 tiles, 1 % gain, 20-count offsets, a 1 % second-tap gain, 1 mm per C of
thermal drift while the board warms by ``--warming`` degrees over the capture).
The calibration never reads the truth; this script compares what it found with
it: the harmonic coefficients at every frequency (their largest error, relative
to the fundamental), the delay map (rms error), the gain map, the leak, alpha; and
it corrects a second sweep of the target at 3.1 m with the result and prints what
is left of it beside the noise, with and without the harmonics.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from calibration_emulation import (  # noqa: E402
    SERIAL,
    apply_pattern,
    fixed_pattern,
    phase_step_frames,
    sensor,
    true_coefficients,
)

from mpitof.calibration import calibrate_phase_steps, prepare, save_calibration  # noqa: E402
from mpitof.cli.calibrate import phase_step_report_lines  # noqa: E402
from mpitof.constants import BASE_FREQUENCY_HZ, SPEED_OF_LIGHT_M_S  # noqa: E402

US = 47_000.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--height", type=int, default=120)
    parser.add_argument("--frequencies", type=int, default=77)
    parser.add_argument("--phase-steps", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--warming", type=float, default=3.0, help="degrees over the capture")
    parser.add_argument("--output", help="keep the calibration in this file (default: a temporary one)")
    args = parser.parse_args()
    indices = list(range(1, args.frequencies + 1))
    f = np.array(indices) * BASE_FREQUENCY_HZ
    pattern = fixed_pattern(args.width, args.height, seed=args.seed, alpha_m_per_c=0.001)
    model = sensor(args.width, args.height, 2.0, pattern, seed=args.seed)
    count = len(indices) * (args.phase_steps + 1)
    t = time.perf_counter()
    frames = phase_step_frames(
        model, indices, US, pattern, phase_steps=args.phase_steps,
        temperature=lambda k: 30.0 + args.warming * k / count,
    )
    render_s = time.perf_counter() - t
    t = time.perf_counter()
    calibration, est = calibrate_phase_steps(frames, 2.0)
    fit_s = time.perf_counter() - t
    print(
        f"{args.width}x{args.height} pixels, {len(indices)} frequencies, {args.phase_steps} shifts + 1 monitor "
        f"each, {frames.raw.shape[0]} frames: rendered in {render_s:.1f} s, calibrated in {fit_s:.1f} s"
    )
    with tempfile.TemporaryDirectory() as tmp:
        calibration = save_calibration(calibration, args.output or Path(tmp) / "calibration.h5", overwrite=True)
        print("what mpitof calibrate prints for it:")
        for line in phase_step_report_lines(calibration, est):
            print("  " + line)
    truth = true_coefficients(f, est.harmonics.orders, est.response)
    error = np.abs(est.harmonics.coefficients - truth)
    worst = int(np.argmax(error.max(axis=1)))
    print(
        f"harmonic coefficients: largest error {error.max():.5f} of the fundamental (n={indices[worst]}), "
        f"rms {float(np.sqrt(np.mean(error**2))):.5f}; limit 0.005"
    )
    print("   n    f [MHz] " + "".join(f"{f'|b{s:+d}|':>9}{'err':>8}" for s in est.harmonics.orders[:4]))
    for i in sorted({0, len(indices) // 4, len(indices) // 2, 3 * len(indices) // 4, len(indices) - 1}):
        cells = "".join(
            f"{abs(est.harmonics.coefficients[i, j]):9.5f}{error[i, j]:8.5f}" for j in range(min(4, error.shape[1]))
        )
        print(f"{indices[i]:4d} {f[i] / 1e6:10.5f} {cells}")
    delay_error = est.maps.delay_m - (pattern.delay_m - pattern.delay_m.mean())
    print(
        f"delay map: {1e3 * float(np.std(pattern.delay_m)):.1f} mm rms hidden, recovered to "
        f"{1e3 * float(np.sqrt(np.mean(delay_error**2))):.3f} mm rms (stated {1e3 * est.delay_std_m:.3f} mm); "
        "limit 2 mm"
    )
    gain = pattern.gain * (1 + pattern.tap_eps / 2)
    gain /= np.median(gain)
    print(f"gain map: {100 * float(np.sqrt(np.mean((est.maps.gain - gain) ** 2))):.3f}% rms error")
    kappa = pattern.tap_eps * (-1 + 1j)
    print(
        f"tap leak coefficient: {float(np.sqrt(np.mean(np.abs(est.maps.leak_coefficient - kappa) ** 2))):.5f} rms "
        f"error of {float(np.sqrt(np.mean(np.abs(kappa) ** 2))):.4f} rms; offset "
        f"{float(np.sqrt(np.mean((est.maps.offset_counts - pattern.offset) ** 2))):.2f} counts rms error"
    )
    th = est.thermal
    print(
        f"temperature coefficient: {1e3 * th.coefficient_m_per_c:.4f} +- {1e3 * th.coefficient_std_m_per_c:.4f} "
        f"mm per C (hidden 1.0000) over {th.span_c:.2f} C, measured={th.measured}"
    )
    other = sensor(args.width, args.height, 3.1, pattern, seed=args.seed + 100)
    raw = np.stack([other.render(ff, US, frequency_index=n) for ff, n in zip(f, indices, strict=True)])
    sweep = {
        "raw": apply_pattern(raw, pattern),
        "frequency_index": np.array(indices),
        "frequency_hz": f,
        "temperature_c": np.full(len(indices), th.reference_c),
        "metadata": {"device": {"serial_number": SERIAL}},
    }
    prepared = prepare(sweep, calibration, harmonics=True)
    z = prepared.z_calibrated
    w = 4 * np.pi * f / SPEED_OF_LIGHT_M_S
    d = (3.1 + pattern.delay_m - pattern.delay_m.mean())[..., None]
    b, s = prepared.harmonics.coefficients, prepared.harmonics.orders
    noise = np.sqrt(2) * other.noise_sigma(f[0], US)[..., None] / np.abs(prepared.response)
    for label, atom in (
        ("with the harmonics", np.exp(1j * w * d) + np.sum(b * np.exp(1j * s * w[:, None] * d[..., None]), axis=-1)),
        ("fundamental alone", np.exp(1j * w * d)),
    ):
        amplitude = np.sum(np.conj(atom) * z, axis=-1) / np.sum(np.abs(atom) ** 2, axis=-1)
        left = np.sqrt(np.mean(np.abs(z - amplitude[..., None] * atom) ** 2) / np.mean(noise**2))
        print(
            f"flat target at 3.1 m corrected, one path {label}: residual {left:.3f} x the noise, amplitude "
            f"phase {1e3 * float(np.std(np.angle(amplitude))):.2f} mrad rms, spread "
            f"{100 * float(np.std(np.abs(amplitude)) / np.mean(np.abs(amplitude))):.2f}%"
        )


if __name__ == "__main__":
    main()
