"""``mpitof calibrate``: measure the board's response h(f) on a flat target.

On a board that can shift its illumination phase (protocol 1.1 firmware) the
command takes a phase-step sweep and also measures the correlation's harmonics,
the per-pixel maps and the temperature coefficient; on a 1.0 board it takes one
sweep per distance, as before.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from mpitof.cli.common import add_config_flags, config_from_args
from mpitof.interrupts import stop_on_signals

#: Calibration file written when ``-o`` is not given.
DEFAULT_OUTPUT = "calibration.h5"
#: Phase shifts per frequency (``mpitof.calibration.phasestep.DEFAULT_PHASE_STEPS``).
DEFAULT_PHASE_STEPS = 32
#: Allowed ``--phase-steps`` besides 0: enough to keep the orders to 15 apart.
PHASE_STEP_RANGE = (16, 1024)

EPILOG = """\
examples:
  mpitof calibrate --distance 2.0                      # the emulator's flat target at 2 m
  mpitof calibrate -d 2.0 -d 3.5 --device usb://1209:0001 -o board7.h5
  mpitof calibrate -d 2.0 --sweep flat-2m.h5           # from a sweep captured earlier
  mpitof calibrate -d 2.0 --phase-steps 0              # no phase steps, even if the board has them
  mpitof calibrate -d 2.0 --sweep calibration-phase-steps-2m.h5   # a kept phase-step sweep
  mpitof capture --calibration calibration.h5          # then use it

The target must be flat, opaque, facing the camera and fill the view.  With a
board and two distances the command asks you to move the target in between.
On firmware with a phase shift (protocol 1.1) one distance takes a phase-step
sweep (--phase-steps shifts per frequency, default 32) that also measures the
harmonics, the delay, gain, offset and leak maps and the temperature coefficient.
exit codes: 0 done, 2 target refused or bad flags, 3 device error, 4 file error,
130 interrupted.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate",
        help="measure the board's per-frequency response on a flat target",
        description="Capture a flat, single-path target at a known distance and estimate "
        "the per-frequency complex response h(f) of the board (delay, contrast roll-off, "
        "PLL phase errors) that capture and solve divide out.  Pixels that do not fit "
        "one path are rejected; a target too dark or not flat is refused.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "-d",
        "--distance",
        type=float,
        action="append",
        required=True,
        metavar="METRES",
        help="distance of the flat target, metres; give it twice for a second distance",
    )
    add_config_flags(p, sweep=True)
    p.add_argument(
        "--sweep",
        action="append",
        metavar="FILE",
        help="use this sweep file of the target instead of capturing (one per --distance)",
    )
    p.add_argument("-o", "--output", metavar="FILE", help=f"calibration file (default {DEFAULT_OUTPUT})")
    p.add_argument("--force", action="store_true", help="replace the output file if it exists")
    p.add_argument("--save-sweeps", metavar="DIR", help="also keep the captured sweeps as files in DIR")
    p.add_argument(
        "--phase-steps",
        type=int,
        default=DEFAULT_PHASE_STEPS,
        metavar="P",
        help=f"phase shifts per frequency on a board that can shift its phase (default "
        f"{DEFAULT_PHASE_STEPS}; 0: the plain flat-target sweep)",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no per-frequency table")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mpitof.calibration import PhaseStepFrames, calibrate_phase_steps, calibrate_sweeps, save_calibration
    from mpitof.calibration.capture import TARGET_SCENE, emulator_target_url, is_emulator_url
    from mpitof.capture.output import check_can_create
    from mpitof.errors import CalibrationError, ConfigError, SettingError, StorageError

    distances = [float(d) for d in args.distance]
    for d in distances:
        if not (math.isfinite(d) and 0.0 < d <= 1000.0):
            raise ConfigError(f"--distance {d:g}: must be in (0, 1000] metres")
    low, high = PHASE_STEP_RANGE
    if args.phase_steps != 0 and not low <= args.phase_steps <= high:
        raise ConfigError(f"--phase-steps {args.phase_steps}: must be 0 or in {low}..{high}")
    output = Path(args.output or DEFAULT_OUTPUT)
    if output.exists() and not args.force:
        raise ConfigError(f"{output}: exists; choose another name with -o or pass --force to replace it")
    if not output.parent.is_dir():
        raise StorageError(f"cannot write {output}: directory {output.parent} does not exist; create it first")
    check_can_create(output)  # before capturing: a read-only place is refused now, not after the sweeps
    config = config_from_args(args)
    if config.sweep.auto_exposure and not args.sweep:
        raise SettingError(
            "mpitof calibrate takes its sweeps at one given integration time, not auto; "
            "give it with -t (e.g. -t 47ms)"
        )
    if args.sweep:
        if len(args.sweep) != len(distances):
            raise ConfigError(
                f"{len(args.sweep)} --sweep file(s) but {len(distances)} --distance(s); give one per file"
            )
        sweeps = [_load(path, len(args.sweep)) for path in args.sweep]
    else:
        sweeps = _capture(args, config, distances)
    phase_steps = isinstance(sweeps[0], PhaseStepFrames)
    try:
        if phase_steps:
            calibration, estimate = calibrate_phase_steps(sweeps[0], distances[0])
        else:
            calibration, estimate = calibrate_sweeps(sweeps, distances)
    except CalibrationError as exc:
        url = config.device.url
        if not args.sweep and url and is_emulator_url(url) and emulator_target_url(url, distances[0]) is None:
            raise CalibrationError(
                f"{exc} (the emulator's calibration target is emulator://{TARGET_SCENE}, not {url})"
            ) from None
        raise
    calibration = save_calibration(calibration, output, overwrite=args.force)
    report = phase_step_report_lines if phase_steps else report_lines
    for line in report(calibration, estimate, table=not args.quiet):
        print(line)
    return 0


def _load(path: str, count: int):  # noqa: ANN202 - a Sweep or PhaseStepFrames
    """A sweep file of the target, or a phase-step sweep file (which must be the only one)."""
    from mpitof.calibration.stepfile import is_phase_step_file, load_phase_steps
    from mpitof.capture.reader import load_sweep
    from mpitof.errors import ConfigError

    if is_phase_step_file(path):
        if count != 1:
            raise ConfigError(f"{path} is a phase-step sweep: give it alone, with one --distance")
        return load_phase_steps(path)
    return load_sweep(path)


def _capture(args: argparse.Namespace, config, distances: list[float]) -> list:  # noqa: ANN001
    from mpitof.calibration import PhaseStepFrames
    from mpitof.calibration.capture import capture_calibration, emulator_target_url
    from mpitof.calibration.stepfile import save_phase_steps
    from mpitof.capture.output import prepare_directory
    from mpitof.config import parse_frequencies

    indices = parse_frequencies(config.sweep.frequencies)
    configured = config.device.url
    keep = prepare_directory(Path(args.save_sweeps)) if args.save_sweeps else None
    sweeps = []
    for i, distance in enumerate(distances):
        url = emulator_target_url(configured, distance)
        if url is None:
            url = str(configured)
            if len(distances) > 1:
                _ask_to_place(distance, first=i == 0)
        elif configured is None and i == 0:
            print(
                "mpitof calibrate: no device configured; using the emulator's flat target "
                f"({url}). Use --device URL for the board.",
                file=sys.stderr,
            )
        path = keep / f"calibration-target-{distance:g}m.h5" if keep else None
        if not args.quiet:
            print(f"capturing {len(indices)} frequencies of the target at {distance:g} m ({url})", file=sys.stderr)
        with stop_on_signals() as stop:
            sweeps.append(
                capture_calibration(
                    url,
                    indices,
                    config.sweep.integration_time_us,
                    # Phase steps calibrate at one distance; two take plain sweeps.
                    phase_steps=args.phase_steps if len(distances) == 1 else 0,
                    path=path,
                    config=config.model_dump(mode="json"),
                    stop=stop,
                )
            )
        if keep and isinstance(sweeps[-1], PhaseStepFrames):
            save_phase_steps(sweeps[-1], keep / f"calibration-phase-steps-{distance:g}m.h5")
    return sweeps


def _ask_to_place(distance: float, *, first: bool) -> None:
    from mpitof.errors import ConfigError

    if not sys.stdin.isatty():
        raise ConfigError(
            "two distances on a board need someone to move the target: run on a terminal, "
            "or capture each distance with mpitof capture and pass the files with --sweep"
        )
    verb = "Place" if first else "Move"
    input(f"{verb} the flat target at {distance:g} m, then press Enter: ")


def report_lines(calibration, estimate, *, table: bool = True) -> list[str]:  # noqa: ANN001
    """What ``mpitof calibrate`` prints: the file, the fit, and per frequency the
    residual phase error."""
    h = calibration.response
    lines = [str(calibration.path), calibration.describe()]
    for fit in estimate.captures:
        rejected = fit.lit_pixels - fit.used_pixels
        lines.append(
            f"target at {fit.distance_m:g} m: {fit.used_pixels} of {fit.lit_pixels} lit pixels fit one "
            f"path ({rejected} rejected, {fit.saturated_pixels} saturated), median SNR "
            f"{fit.median_snr_db:.1f} dB per frequency"
        )
    if calibration.distance_mismatch_m is not None:
        lines.append(
            f"the distances agree: delay between the sweeps {100 * calibration.distance_mismatch_m:+.2f} cm"
        )
    term = calibration.phase_departure_rad
    lines.append(
        f"response: constant delay {calibration.delay_m:.4f} m, phase offset "
        f"{calibration.phase_offset_rad * 1e3:+.1f} mrad, per-frequency phase terms "
        f"{1e3 * float(np.sqrt(np.mean(term**2))):.1f} mrad rms; contrast |h| "
        f"{np.abs(h).max():.3f}..{np.abs(h).min():.3f}, ripple {100 * calibration.amplitude_ripple:.2f}%"
    )
    lines.append(
        f"residual phase error: {1e3 * float(np.sqrt(np.mean(calibration.phase_std_rad**2))):.3f} mrad rms "
        f"in h (one sigma), {1e3 * float(np.sqrt(np.mean(calibration.residual_phase_rad**2))):.2f} mrad rms "
        "per pixel after calibration"
    )
    if table:
        lines.append(
            "   n    f [MHz]    |h|   phase [rad]  term [mrad]  sigma(h) [mrad]  pixel rms [mrad]"
        )
        for i, n in enumerate(calibration.frequency_index):
            lines.append(
                f"{int(n):4d} {calibration.frequency_hz[i] / 1e6:10.5f} {abs(h[i]):6.4f} "
                f"{np.angle(h[i]):+12.5f} {1e3 * term[i]:+12.2f} {1e3 * calibration.phase_std_rad[i]:16.4f} "
                f"{1e3 * calibration.residual_phase_rad[i]:17.2f}"
            )
    return lines


#: Frequencies of the harmonic table (evenly picked from the calibration's).
HARMONIC_TABLE_ROWS = 6


def phase_step_report_lines(calibration, estimate, *, table: bool = True) -> list[str]:  # noqa: ANN001
    """What ``mpitof calibrate`` prints after a phase-step sweep: the file, the fit,
    the harmonic coefficients at a few frequencies and the pixel maps' statistics."""
    h = calibration.response
    maps = calibration.pixel_maps
    lines = [str(calibration.path), calibration.describe()]
    lines.append(
        f"phase-step target at {calibration.distances_m[0]:g} m: {estimate.used_pixels} of "
        f"{estimate.lit_pixels} lit pixels fit one path, {int(estimate.shifts.min())}.."
        f"{int(estimate.shifts.max())} shifts per frequency"
    )
    lines.append(
        f"response: constant delay {calibration.delay_m:.4f} m, contrast |h| {np.abs(h).max():.3f}.."
        f"{np.abs(h).min():.3f}, phase of h known to "
        f"{1e3 * float(np.sqrt(np.mean(calibration.phase_std_rad**2))):.3f} mrad rms"
    )
    measured = maps.measured
    delay = maps.delay_m[measured] * 1e3
    gain = maps.gain[measured]
    kappa = np.abs(maps.leak_coefficient[measured])
    lines.append(
        f"delay map: {delay.std():.2f} mm rms, {delay.min():+.1f}..{delay.max():+.1f} mm, each known to "
        f"{1e3 * estimate.delay_std_m:.3f} mm; gain {100 * gain.std():.2f}% rms; offset "
        f"{float(np.mean(maps.offset_counts)):.1f} counts, {float(np.std(maps.offset_counts)):.1f} rms; "
        f"tap leak |kappa| {float(np.sqrt(np.mean(kappa**2))):.4f} rms ({int(measured.sum())} of "
        f"{measured.size} pixels measured)"
    )
    if calibration.thermal_measured:
        lines.append(
            f"temperature coefficient: {1e3 * calibration.thermal_coefficient_m_per_c:+.3f} +- "
            f"{1e3 * calibration.thermal_coefficient_std_m_per_c:.3f} mm per C over "
            f"{calibration.temperature_span_c:.2f} C, from {calibration.temperature_c:.2f} C"
        )
    else:
        lines.append(
            f"temperature coefficient: not measured (the frames span {calibration.temperature_span_c:.2f} C, "
            "under 0.5 C); alpha = 0"
        )
    if table:
        harmonics = calibration.harmonics
        orders = [int(s) for s in harmonics.orders]
        lines.append("   n    f [MHz]    |h|  " + "".join(f"{f'|b{s:+d}|':>9}" for s in orders))
        count = calibration.frequency_index.size
        rows = sorted({int(round(i)) for i in np.linspace(0, count - 1, min(HARMONIC_TABLE_ROWS, count))})
        for i in rows:
            lines.append(
                f"{int(calibration.frequency_index[i]):4d} {calibration.frequency_hz[i] / 1e6:10.5f} "
                f"{abs(h[i]):6.4f}" + "".join(f"{abs(b):9.5f}" for b in harmonics.coefficients[i])
            )
    return lines
