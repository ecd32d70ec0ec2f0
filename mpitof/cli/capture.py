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
  mpitof capture --adaptive --target-depth-std 1cm --max-frames 30
                                                  # only the frequencies the scene needs

--adaptive captures a first stage spanning the candidates (--frequencies, default
1..77), decomposes it, and captures more only for the pixels whose path count is not
settled or whose depth std is above the target, until every pixel meets it or a
budget (--max-frames, --max-time) is spent; --resume finishes an interrupted one.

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
    p.add_argument(
        "--adaptive",
        action="store_true",
        help="capture adaptively: a first stage spanning --frequencies (the candidates), then only "
        "what the pixels short of the target need ([adaptive] enabled)",
    )
    p.add_argument(
        "--target-depth-std",
        metavar="LENGTH",
        help="with --adaptive: the depth std every pixel must reach, with its unit: 1cm (default), 5mm, 0.02m",
    )
    p.add_argument(
        "--max-frames",
        metavar="N",
        help="with --adaptive: capture at most N frames, the first stage included",
    )
    p.add_argument(
        "--max-time",
        metavar="S",
        help="with --adaptive: spend at most this capture time (exposure plus the time between "
        "stages): 2s, 500ms, or a bare number of seconds",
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
    config = _with_adaptive_flags(args, config_from_args(args))
    if args.force_other_board and not args.resume:
        raise SettingError("--force-other-board goes with --resume FILE")
    adaptive = config.adaptive.enabled and not args.resume
    if args.resume and _is_adaptive_file(args.resume):
        adaptive = True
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
        return _capture_and_solve(args, config, solving, calibration, where, adaptive=adaptive)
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


def _capture_and_solve(args, config, solving: bool, calibration, where: dict[str, Any], *, adaptive: bool = False) -> int:
    import mpitof
    from mpitof.capture.output import resolve_output
    from mpitof.capture.reader import load_sweep
    from mpitof.capture.sweep import resume_sweep, run_sweep

    config = _replay_defaults(config)
    k = config.solver.max_components
    with mpitof.open_camera(
        config.device_url, timeout_s=config.device.timeout_s, retries=config.device.retries
    ) as cam:
        info = cam.info
        if args.resume and adaptive:
            return _resume_adaptive(args, config, solving, calibration, where, cam)
        if adaptive:
            return _capture_adaptive(args, config, solving, calibration, where, cam)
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
def _with_adaptive_flags(args: argparse.Namespace, config):
    """The config with ``--adaptive`` and its budget flags applied (each checked, in one line)."""
    from mpitof.config import ascii_int, parse_length_m, parse_time_s

    flags = {"--target-depth-std": args.target_depth_std, "--max-frames": args.max_frames, "--max-time": args.max_time}
    given = [flag for flag, value in flags.items() if value is not None]
    if given and args.resume:
        raise SettingError(f"{given[0]} cannot change an adaptive sweep being resumed; it keeps its own settings")
    if given and not (args.adaptive or config.adaptive.enabled):
        raise SettingError(f"{given[0]} goes with --adaptive")
    changes: dict[str, Any] = {}
    if args.adaptive:
        changes["enabled"] = True
    if args.target_depth_std is not None:
        target = parse_length_m(args.target_depth_std, what="--target-depth-std")
        if not target > 0:
            raise SettingError(f"--target-depth-std must be more than 0, got {args.target_depth_std!r}; e.g. 1cm")
        changes["target_depth_std"] = target
    if args.max_frames is not None:
        try:
            frames = ascii_int(args.max_frames)
        except ValueError:
            raise SettingError(f"--max-frames must be a whole number of frames, got {args.max_frames!r}") from None
        if frames < 1:
            raise SettingError(f"--max-frames must be at least 1, got {frames}; leave it out for no limit")
        changes["max_frames"] = frames
    if args.max_time is not None:
        seconds = parse_time_s(args.max_time, what="--max-time")
        if not seconds > 0:
            raise SettingError(f"--max-time must be more than 0, got {args.max_time!r}; e.g. 2s")
        changes["max_time"] = seconds
    if not changes:
        return config
    return config.model_copy(update={"adaptive": config.adaptive.model_copy(update=changes)})


def _is_adaptive_file(path: str) -> bool:
    """Whether ``path`` is an adaptive sweep file (False for anything unreadable:
    the resume then says what is wrong with it)."""
    from mpitof.capture.layout import open_sweep_file

    try:
        with open_sweep_file(path) as h5:
            return "adaptive" in h5["entry"]
    except (MpitofError, OSError, KeyError):
        return False


class _GrowingProgress:
    """A :class:`FrameProgress` whose total grows with each stage of an adaptive sweep."""

    def __init__(self, bar: FrameProgress) -> None:
        self.bar = bar

    def __call__(self, event: Any) -> None:
        if event.total != self.bar.total:
            self.bar.set_total(event.total)
        self.bar(event)


def _adaptive_settings(config, candidates: list[int], k: int):
    from mpitof.capture.adaptive import AdaptiveSettings

    a = config.adaptive
    return AdaptiveSettings(
        target_depth_std_m=float(a.target_depth_std),
        max_frames=a.max_frames,
        max_time_s=a.max_time,
        max_components=k,
        candidates=tuple(candidates),
        integration_time_us=float(config.sweep.integration_time_us),
    )


def _print_adaptive(sweep) -> None:
    info = sweep.metadata.get("adaptive") or {}
    stages = info.get("stages", [])
    candidates = len(info.get("candidates", [])) or len(sweep)
    budget = " (a budget ended it)" if info.get("budget_exhausted") else ""
    print(
        f"adaptive: {len(sweep)} of {candidates} candidate frequencies in {max(len(stages) - 1, 0)} stage(s); "
        f"ended: {info.get('finished_reason') or '-'}{budget}"
    )


def _capture_adaptive(args, config, solving: bool, calibration, where: dict[str, Any], cam) -> int:
    from mpitof.capture.adaptive import adaptive_sweep
    from mpitof.capture.output import resolve_output
    from mpitof.capture.reader import load_sweep
    from mpitof.capture.sampling import prepare_sampling

    info = cam.info
    candidates = parse_frequencies(config.sweep.frequencies, max_index=int(info.max_frequency_index))
    most = len(candidates) if config.adaptive.max_frames is None else min(len(candidates), config.adaptive.max_frames)
    # The planner decomposes between stages, --no-solve or not: its K must fit the frames it may take.
    if config.adaptive.max_frames is not None and config.adaptive.max_frames < 3 <= len(candidates):
        raise SettingError(
            f"a frame budget of {config.adaptive.max_frames} is below the 3 frames one path needs (2K+1); "
            "raise --max-frames ([adaptive] max_frames)"
        )
    k = components_for(config, most, explicit=args.max_components is not None, no_solve="capture without --adaptive")
    if calibration is not None:
        from mpitof.calibration import check_plan

        check_plan(calibration, serial_number=info.serial_number, frequency_index=candidates)
    settings = _adaptive_settings(config, candidates, k)
    if config.sweep.buckets != 4 or config.sweep.phase_shift_steps:
        prepare_sampling(cam, candidates, config.sweep.buckets, config.sweep.phase_shift_steps)
    if config.sweep.roi_window is not None:  # refused in one line before a file is created
        cam.set_roi(config.sweep.roi_window)
    choice = _auto_exposure(cam, candidates, config) if config.sweep.auto_exposure else None
    path, _ = resolve_output(args.output, config.output.directory, config.output.filename_template)
    start = time.perf_counter()
    with FrameProgress(0, quiet=args.quiet, desc="adaptive") as bar, stop_on_signals() as stop:
        try:
            adaptive_sweep(
                cam,
                settings,
                path=path,
                config=config.model_dump(mode="json"),
                calibration=calibration,
                harmonics=config.solver.harmonics,
                amplitudes=config.solver.amplitudes,
                progress=_GrowingProgress(bar),
                stop=stop,
                auto_exposure=choice,
            )
        except SettingError as exc:
            if not path.exists():
                raise
            raise SettingError(f"{exc}; the frames captured so far are kept in {path} (aborted)") from None
    where.update(path=path, phase="solve" if solving else "capture")
    sweep = load_sweep(path)
    if choice is not None:
        _report_saturation(sweep, choice)
    return _after_adaptive(args, config, solving, calibration, path, sweep, len(sweep), start, cam, stop)


def _resume_adaptive(args, config, solving: bool, calibration, where: dict[str, Any], cam) -> int:
    from mpitof.capture.adaptive import resume_adaptive_sweep
    from mpitof.capture.reader import load_sweep

    path = Path(args.resume)
    before = len(load_sweep(path))
    start = time.perf_counter()
    with FrameProgress(0, quiet=args.quiet, desc="resume") as bar, stop_on_signals() as stop:
        resume_adaptive_sweep(
            cam,
            path,
            calibration=calibration,
            harmonics=config.solver.harmonics,
            amplitudes=config.solver.amplitudes,
            progress=_GrowingProgress(bar),
            stop=stop,
            allow_other_board=args.force_other_board,
        )
    where.update(path=path, phase="solve" if solving else "capture")
    sweep = load_sweep(path)
    return _after_adaptive(args, config, solving, calibration, path, sweep, len(sweep) - before, start, cam, stop)


def _after_adaptive(args, config, solving, calibration, path, sweep, captured_now, start, cam, stop) -> int:
    """Print the summary of a finished adaptive sweep, then decompose every frame it captured."""
    elapsed = time.perf_counter() - start
    print_summary(path, sweep, captured_now, elapsed, getattr(cam, "stats", None))
    _print_adaptive(sweep)
    if stop.is_set():  # the signal came during the last frame: the plan finished
        state = "complete (every frame kept)"
        if solving:
            state += f" but not decomposed; decompose it with: mpitof solve {path}"
        raise CaptureInterrupted(f"interrupted ({interrupts.signal_name()}) during the last frame: {path} is {state}")
    if solving:
        _decompose(path, config, _components(config, args, len(sweep)), calibration)
    return 0


def _replay_defaults(config):
    """Over ``replay://``, what the recording did where nothing was configured: its
    frequencies (in its order) and its integration time, so that
    ``mpitof capture --device replay://FILE`` replays the whole file.  A value given by a
    flag, the environment or a config file is kept (and refused by the replay board if the
    file does not have it)."""
    if not config.device_url.startswith("replay:"):
        return config
    given = config.sweep.model_fields_set
    update: dict[str, Any] = {}
    if "frequencies" in given and "integration_time_us" in given:
        return config
    from mpitof.driver.urls import replay_path
    from mpitof.emulator.replay import load_recording

    recording = load_recording(replay_path(config.device_url), url=config.device_url)
    if "frequencies" not in given:
        update["frequencies"] = ",".join(str(n) for n in dict.fromkeys(int(n) for n in recording.frequency_index))
    times = {float(t) for t in recording.integration_time_us}
    if "integration_time_us" not in given and len(times) == 1:
        update["integration_time_us"] = times.pop()
    return config.model_copy(update={"sweep": config.sweep.model_copy(update=update)})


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
