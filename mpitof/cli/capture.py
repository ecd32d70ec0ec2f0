"""``mpitof capture``: sweep the modulation frequencies into a crash-safe HDF5 file."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from mpitof import interrupts
from mpitof.cli.common import (
    add_config_flags,
    add_model_options,
    announce_device,
    components_for,
    config_from_args,
)
from mpitof.config import parse_frequencies
from mpitof.console import FrameProgress, print_summary
from mpitof.errors import CaptureInterrupted, ConfigError, MpitofError, SettingError
from mpitof.interrupts import stop_on_signals

EPILOG = """\
examples:
  mpitof capture --frequencies 77                 # the paper's sweep, 1..77
  mpitof capture -f 3:40 -t 10ms -o scan.h5       # a range, 10 ms frames
  mpitof capture -f 77 -t auto                    # the time from a short pre-exposure
  mpitof capture -f 1,2,5,9 --device usb://1209:0001
  mpitof capture -f 77 --buckets 8                # 8 buckets: no 3rd/5th-harmonic ghosts
  mpitof capture -f 77 --roi 40:120,30:90         # read out only that window (x0:x1,y0:y1)
  mpitof capture --resume captures/sweep-20261213-0003.h5

K paths per pixel need 2K+1 frequencies: with fewer, K is lowered (and said so);
an explicit --max-components they cannot carry is refused before capturing.

exit codes: 0 done, 2 bad flags/config/settings, 3 device error, 4 file error,
5 solver error, 130 interrupted (the file keeps every frame and is marked aborted;
a complete sweep interrupted while it is decomposed stays complete, undecomposed).
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "capture",
        help="capture a frequency sweep to an HDF5 file",
        description="Capture one 4- (or 8-) bucket frame per modulation frequency n*f0 and write "
        "each frame to an HDF5 sweep file as it arrives; then decompose the sweep.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_config_flags(p, sweep=True)
    p.add_argument(
        "--buckets",
        type=int,
        metavar="N",
        help="buckets per frame: 4 (default) or 8 (protocol 1.1 boards; twice the exposure time)",
    )
    p.add_argument(
        "--phase-shift",
        type=int,
        metavar="STEPS",
        help="delay the illumination by STEPS PLL steps of 2pi/(8C) at every frequency (protocol 1.1 boards)",
    )
    p.add_argument(
        "--roi",
        metavar="X0:X1,Y0:Y1",
        help="read out only this window of the sensor, in sensor pixels, half-open (e.g. 40:120,30:90; "
        "protocol 1.2 boards): fewer bytes, a smaller file, a faster solve",
    )
    p.add_argument("-o", "--output", metavar="PATH", help="output file, or a directory for an auto-numbered file")
    p.add_argument("--resume", metavar="FILE", help="finish an aborted or incomplete sweep file")
    p.add_argument(
        "--force-other-board",
        action="store_true",
        help="with --resume: resume even on another board (serial number) than the one that "
        "started the file; each frame records which board captured it",
    )
    p.add_argument("--no-solve", action="store_true", help="do not decompose the sweep after capture")
    p.add_argument("--max-components", type=int, metavar="K", help="most paths per pixel (default 3)")
    p.add_argument("--method", choices=("auto", "omp"), help="decomposition method (default auto)")
    p.add_argument(
        "--calibration",
        metavar="FILE",
        help="calibration file from mpitof calibrate, applied when decomposing "
        "(default: [solver] calibration, $MPITOF_CALIBRATION)",
    )
    add_model_options(p)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--no-daemon",
        action="store_true",
        help="drive the board directly even when a capture daemon runs (by default the sweep is "
        "submitted to the daemon that owns the device, and followed)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    for flag, value in (("--output", args.output), ("--resume", args.resume)):
        if value is not None and not value.strip():  # never a silent fall-back
            raise ConfigError(f"{flag} is empty; give a file name")
    config = config_from_args(args)
    if args.force_other_board and not args.resume:
        raise SettingError("--force-other-board goes with --resume FILE")
    daemon = None if args.no_daemon else _daemon_client(config)
    if daemon is not None and args.force_other_board:
        raise SettingError(
            "the capture daemon never resumes a file on another board; "
            "pass --no-daemon to resume it directly with --force-other-board"
        )
    if daemon is not None and (config.sweep.buckets != 4 or config.sweep.phase_shift_steps):
        raise SettingError(  # never a silent fall-back to 4 unshifted buckets
            "the capture daemon captures 4 buckets, unshifted; pass --no-daemon to capture "
            "with --buckets or --phase-shift directly"
        )
    if daemon is not None and config.sweep.roi is not None:
        raise SettingError(  # never a silent fall-back to the whole sensor
            "the capture daemon reads out the whole sensor; pass --no-daemon to capture with --roi directly"
        )
    if args.resume and args.roi is not None:
        raise SettingError("--roi does not go with --resume: a resumed sweep keeps the window its file records")
    if daemon is not None:
        from mpitof.daemon.follow import capture_through_daemon

        return capture_through_daemon(args, config, daemon)
    solving = config.solver.enabled and not args.no_solve
    calibration = None
    if solving and config.solver.calibration is not None:
        from mpitof.calibration import load_calibration

        calibration = load_calibration(config.solver.calibration)
    announce_device(config)
    # Where the command is, for the one line an interrupt prints: "capture" until
    # the sweep is complete on disk (its path is then set), then "solve".
    where: dict[str, Any] = {"phase": "capture", "path": None}
    try:
        return _capture_and_solve(args, config, solving, calibration, where)
    except KeyboardInterrupt:
        path = where["path"]
        if path is None:
            raise
        interrupts.acknowledge()
        if solving and _has_decomposition(path):  # the signal came while it was written: finished
            state = "complete and decomposed (the decomposition was written in full)"
        elif solving:
            state = f"complete (every frame kept) but not decomposed; decompose it with: mpitof solve {path}"
        else:
            state = "complete (every frame kept)"
        phase = "while decomposing" if where["phase"] == "solve" else "after the capture"
        raise CaptureInterrupted(f"interrupted ({interrupts.signal_name()}) {phase}: {path} is {state}") from None


def _capture_and_solve(args, config, solving: bool, calibration, where: dict[str, Any]) -> int:
    import mpitof
    from mpitof.capture.output import resolve_output
    from mpitof.capture.reader import load_sweep
    from mpitof.capture.sweep import resume_sweep, run_sweep

    k = config.solver.max_components
    with mpitof.open_camera(
        config.device_url, timeout_s=config.device.timeout_s, retries=config.device.retries
    ) as cam:
        info = cam.info
        if args.resume:
            path = Path(args.resume)
            before = load_sweep(path)
            missing = before.metadata["missing_indices"]
            if solving:  # checked before capturing, as for a new sweep
                k = _components(config, args, len(before) + len(missing))
            start = time.perf_counter()
            with FrameProgress(len(missing), quiet=args.quiet, desc="resume") as progress, stop_on_signals() as stop:
                sweep = resume_sweep(cam, path, progress=progress, stop=stop, allow_other_board=args.force_other_board)
            where.update(path=path, phase="solve" if solving else "capture")
            captured_now = len(missing)
        else:
            indices = parse_frequencies(config.sweep.frequencies, max_index=int(info.max_frequency_index))
            if solving:
                k = _components(config, args, len(indices))
            if calibration is not None:  # refuse a calibration that cannot apply before capturing
                from mpitof.calibration import check_plan

                check_plan(calibration, serial_number=info.serial_number, frequency_index=indices)
            roi = config.sweep.roi_window
            if roi is not None:  # refused in one line before a file is created
                cam.set_roi(roi)
            path, _ = resolve_output(args.output, config.output.directory, config.output.filename_template)
            start = time.perf_counter()
            choice = _auto_exposure(cam, indices, config) if config.sweep.auto_exposure else None
            t_us = config.sweep.integration_time_us if choice is None else choice.integration_time_us
            with FrameProgress(len(indices), quiet=args.quiet, desc="capture") as progress, stop_on_signals() as stop:
                run_sweep(
                    cam,
                    indices,
                    t_us,
                    path=path,
                    config=config.model_dump(mode="json"),
                    progress=progress,
                    stop=stop,
                    buckets=config.sweep.buckets,
                    phase_shift_steps=config.sweep.phase_shift_steps,
                    auto_exposure=choice,
                )
            where.update(path=path, phase="solve" if solving else "capture")
            sweep = load_sweep(path)
            if choice is not None:
                _report_saturation(sweep, choice)
            captured_now = len(indices)
        elapsed = time.perf_counter() - start
        stats = getattr(cam, "stats", None)

    print_summary(path, sweep, captured_now, elapsed, stats)
    if stop.is_set():  # the signal came during the last frame: the capture is whole
        state = "complete (every frame kept)"
        if solving:
            state += f" but not decomposed; decompose it with: mpitof solve {path}"
        raise CaptureInterrupted(f"interrupted ({interrupts.signal_name()}) during the last frame: {path} is {state}")
    if solving:
        _decompose(path, config, k, calibration)
    return 0


def _auto_exposure(cam, indices: list[int], config):
    """Choose the integration time from a pre-exposure, sampled as the sweep will be."""
    from mpitof.capture.exposure import auto_exposure
    from mpitof.capture.sampling import prepare_sampling
    from mpitof.capture.sweep import check_plan

    check_plan(cam, indices, float(cam.info.min_integration_time_us))
    prepare_sampling(cam, indices, config.sweep.buckets, config.sweep.phase_shift_steps)
    choice = auto_exposure(cam, indices)
    print(
        f"auto-exposure: {choice.reason}; {choice.frames} frames, {choice.elapsed_s:.2f} s",
        file=sys.stderr,
    )
    return choice


def _report_saturation(sweep, choice) -> None:
    """Say on stderr which frames came back saturated at the choice's percentile (they are kept)."""
    from mpitof.capture.exposure import saturated_frames

    if len(sweep) == 0:
        return
    hit = saturated_frames(sweep.raw, full_scale=choice.full_scale_counts, percentile=choice.percentile)
    if hit.any():
        shown = ", ".join(str(int(n)) for n in sweep.frequency_index[hit][:8])
        print(
            f"auto-exposure: {int(hit.sum())} of {hit.size} frames came back saturated at the "
            f"{choice.percentile:g}th percentile (n = {shown}{', ...' if hit.sum() > 8 else ''}); "
            "they are kept, and the solver leaves their saturated samples out",
            file=sys.stderr,
        )


def _components(config, args: argparse.Namespace, n_frequencies: int) -> int:
    return components_for(
        config, n_frequencies, explicit=args.max_components is not None, no_solve="pass --no-solve"
    )


def _decompose(path: Path, config, k: int, calibration) -> None:
    """Decompose the complete sweep in ``path`` and print the summary."""
    from mpitof.capture.decompose import decompose_file

    summary = decompose_file(
        path,
        max_components=k,
        method=config.solver.method,
        noise_sigma=config.solver.noise_sigma,
        calibration=calibration,
        harmonics=config.solver.harmonics,
        amplitudes=config.solver.amplitudes,
    )
    if calibration is not None:
        print(f"calibration: {config.solver.calibration}")
    for line in summary.lines():
        print(line)


def _has_decomposition(path: Path) -> bool:
    from mpitof.capture.layout import open_sweep_file

    try:
        with open_sweep_file(path) as h5:
            return "decomposition" in h5["entry"]
    except (MpitofError, OSError, KeyError):
        return False


def _daemon_client(config):
    """A client of the capture daemon that owns the configured device, or None."""
    from mpitof.daemon import SOCKET_NAME

    if not (Path(config.daemon.socket_directory).expanduser() / SOCKET_NAME).is_socket():
        return None
    from mpitof.daemon.client import find_daemon

    return find_daemon(config)
