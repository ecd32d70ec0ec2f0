"""Sweeps: capturing a frequency plan into memory and a crash-safe file.

:func:`run_sweep` drives a :class:`~mpitof.driver.Camera` through a plan, writing
each frame through a :class:`~mpitof.capture.store.SweepWriter` as it arrives;
:func:`resume_sweep` captures only what an interrupted file lacks.  Both return a
:class:`~mpitof.capture.reader.Sweep` (the raw stack of the frames that were
captured, their read-back headers, and the file's metadata), the form
:func:`~mpitof.capture.reader.load_sweep` reads back; both names are re-exported
here.
"""

from __future__ import annotations

import dataclasses
import json
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mpitof.capture.fileformat import (
    MODE_ADAPTIVE,
    STATUS_ABORTED,
    STATUS_COMPLETE,
    STATUS_IN_PROGRESS,
    attr_text,
)
from mpitof.capture.layout import open_sweep_file
from mpitof.capture.reader import Sweep, load_sweep
from mpitof.capture.sampling import file_roi_of, prepare_sampling, roi_of, sampling_of
from mpitof.capture.store import SweepWriter
from mpitof.errors import CaptureInterrupted, MpitofError, SettingError, StorageError

if TYPE_CHECKING:
    from mpitof.capture.exposure import ExposureChoice

__all__ = [
    "ProgressCallback",
    "Sweep",
    "SweepProgress",
    "camera_sweep",
    "check_plan",
    "load_sweep",
    "open_sweep_writer",
    "reopen_sweep_writer",
    "resume_sweep",
    "run_sweep",
]


@dataclasses.dataclass(frozen=True)
class SweepProgress:
    """What a progress callback receives after each frame.

    Attributes
    ----------
    done, total : int
        Frames captured so far in this run, and frames this run will capture.
    frame : Frame
        The frame just captured.
    path : Path or None
        The file being written.
    """

    done: int
    total: int
    frame: Any
    path: Path | None


ProgressCallback = Callable[[SweepProgress], None]


def _frames_to_sweep(frames: list[Any], metadata: dict[str, Any], path: Path | None) -> Sweep:
    if frames:
        raw = np.stack([np.asarray(f.buckets) for f in frames])
    else:
        raw = np.zeros((0, 4, 0, 0), dtype=np.uint16)
    roi = getattr(frames[0], "roi", None) if frames else None

    def col(attr: str, dtype: str) -> np.ndarray:
        return np.array([getattr(f, attr) for f in frames], dtype=dtype)

    return Sweep(
        raw=raw,
        frequency_index=col("frequency_index", "i4"),
        frequency_hz=col("frequency_hz", "f8"),
        integration_time_us=col("integration_time_us", "f8"),
        frame_counter=col("frame_counter", "i8"),
        timestamp_s=col("timestamp_s", "f8"),
        temperature_c=col("temperature_c", "f8"),
        metadata=metadata,
        path=path,
        phase_shift_steps=np.array([getattr(f, "phase_shift_steps", 0) for f in frames], dtype="i4"),
        phase_shift_rad=np.array([getattr(f, "phase_shift_rad", 0.0) for f in frames], dtype="f8"),
        roi=None if roi is None else tuple(int(v) for v in roi),  # type: ignore[arg-type]
    )


def check_plan(camera: Any, indices: Sequence[int], integration_time_us: float) -> None:
    """Check a plan against the board's limits before anything is captured.

    Raises
    ------
    SettingError
        Naming the allowed range, for any index or integration time out of range.
    """
    info = camera.info
    top = int(info.max_frequency_index)
    if not indices:
        raise SettingError("the sweep has no frequencies")
    bad = [int(n) for n in indices if not 1 <= int(n) <= top]
    if bad:
        raise SettingError(
            f"frequency index {bad[0]} is outside the board's range 1..{top}"
        )
    lo, hi = float(info.min_integration_time_us), float(info.max_integration_time_us)
    if not lo <= float(integration_time_us) <= hi:
        raise SettingError(
            f"integration time {integration_time_us:g} us is outside the board's range "
            f"{lo:g}..{hi:g} us"
        )


def _device_metadata(camera: Any) -> dict[str, Any]:
    meta = getattr(camera, "device_metadata", None)
    if callable(meta):
        return dict(meta())
    info = camera.info
    return json.loads(info.model_dump_json()) if hasattr(info, "model_dump_json") else {}


def _source(device: dict[str, Any]) -> str:
    return "emulator" if device.get("source") == "emulator" else "hardware"


def open_sweep_writer(
    camera: Any,
    frequencies: Sequence[int],
    integration_time_us: float,
    path: str | Path,
    config: dict[str, Any] | None = None,
    *,
    auto_exposure: ExposureChoice | None = None,
    adaptive_settings: str | None = None,
) -> SweepWriter:
    """Check a plan against the board, then create its sweep file.

    Its frames have the bucket count the camera samples now and the size of its
    readout window (:attr:`Camera.roi <mpitof.driver.Camera.roi>`, recorded as
    ``/entry@roi``), and it records the camera's phase shift as planned, and
    ``auto_exposure`` (the choice of the integration time, if it was chosen so) as
    ``/entry@auto_exposure``.  With ``adaptive_settings`` (JSON) the file is
    an adaptive sweep whose slots are the candidate ``frequencies``
    (:mod:`mpitof.capture.adaptive.sweep`).

    Raises
    ------
    SettingError
        If the plan is outside the board's limits (then no file is created).
    StorageError
        If the file exists or cannot be created.
    """
    indices = [int(n) for n in frequencies]
    check_plan(camera, indices, integration_time_us)
    device = _device_metadata(camera)
    info = camera.info
    buckets, steps = sampling_of(camera)
    roi = roi_of(camera)
    height, width = (int(info.height), int(info.width)) if roi is None else (roi[3] - roi[2], roi[1] - roi[0])
    return SweepWriter.create(
        path,
        frequency_indices=indices,
        integration_time_us=integration_time_us,
        height=height,
        width=width,
        roi=roi,
        buckets=buckets,
        source=_source(device),
        device=device,
        config=config or {},
        phase_shift_steps=steps,
        attributes=None if auto_exposure is None else {"auto_exposure": auto_exposure.to_json()},
        adaptive_settings=adaptive_settings,
    )


def reopen_sweep_writer(
    camera: Any, path: str | Path, *, allow_other_board: bool = False, adaptive: bool = False
) -> tuple[SweepWriter, list[int], float]:
    """Reopen an aborted or incomplete sweep file for its missing frequencies.

    The writer holds the file's lock until it is finished or closed.  The camera's
    device is added to the file's ``@devices`` and recorded for each slot it
    captures.  The camera is set to the file's bucket count, planned phase shift
    and readout window first (a file from before format 1.1: 4 buckets, unshifted;
    without ``@roi``: the whole sensor).

    Returns
    -------
    (writer, missing, integration_time_us)
        ``missing`` is in plan order and may be empty (every frame is on disk, only
        the final status was never written): then finish the writer ``complete``.
        With ``adaptive`` (the file must be an adaptive sweep) it is every slot
        not captured yet; the adaptive resume chooses among them.

    Raises
    ------
    SweepLockedError
        If another process (or writer) is writing the file.
    OtherBoardError
        If the file was captured on another board (serial number) and
        ``allow_other_board`` is false.
    StorageError
        If the file is complete, not a sweep, was captured from another kind of
        device (emulator or hardware) than ``camera``, or with a bucket count the
        camera does not sample; or if it is an adaptive sweep and ``adaptive`` is
        false (or the other way round).
    SettingError
        If its missing frequencies are outside the board's limits, or the board
        cannot sample the file's bucket count, phase shift or window (the file is
        then marked ``aborted``, its frames kept).
    """
    path = Path(path)
    with open_sweep_file(path) as h5:
        entry = h5["entry"]
        integration = float(entry.attrs["planned_integration_time_us"])
        source = str(entry.attrs.get("source", ""))
        buckets = int(h5["entry/sweep/raw"].shape[1])
        steps = int(entry.attrs.get("planned_phase_shift_steps", 0))
        file_roi = file_roi_of(entry.attrs)
        is_adaptive = "adaptive" in entry and str(attr_text(entry.attrs.get("mode", ""))) == MODE_ADAPTIVE
    if is_adaptive != adaptive:
        raise StorageError(
            f"{path} is an adaptive sweep; resume it with mpitof capture --resume (resume_adaptive_sweep)"
            if is_adaptive
            else f"{path} is not an adaptive sweep; resume it with mpitof capture --resume (resume_sweep)"
        )
    device = _device_metadata(camera)
    now_source = _source(device)
    if now_source != source:
        raise StorageError(
            f"{path} was captured from {source}, but the device now is {now_source}; "
            "resume it with the same kind of device"
        )
    writer = SweepWriter.resume(path, device=device, allow_other_board=allow_other_board)
    missing = writer.missing_indices
    if missing:
        try:
            check_plan(camera, missing, integration)
            now = prepare_sampling(camera, missing, buckets, steps)
            if file_roi is not None or roi_of(camera) is not None:
                camera.set_roi(file_roi)
            if now[0] != buckets:
                raise StorageError(
                    f"{path} holds {buckets}-bucket frames, but the camera samples {now[0]}; "
                    "resume it with a board that samples as many"
                )
        except MpitofError:
            writer.finish(STATUS_ABORTED)
            raise
    return writer, missing, integration


def run_sweep(
    camera: Any,
    frequencies: Sequence[int],
    integration_time_us: float,
    *,
    path: str | Path | None = None,
    writer: SweepWriter | None = None,
    config: dict[str, Any] | None = None,
    progress: ProgressCallback | None = None,
    stop: threading.Event | None = None,
    buckets: int | None = None,
    phase_shift_steps: int | None = None,
    roi: tuple[int, int, int, int] | None = None,
    auto_exposure: ExposureChoice | None = None,
) -> Sweep:
    """Capture one frame per frequency index, writing each to disk as it arrives.

    Parameters
    ----------
    camera : Camera
        An open camera.
    frequencies : sequence of int
        Frequency indices n to capture, in order.
    integration_time_us : float
        Integration time for every frame.
    path : path-like, optional
        A new sweep file to write (never overwritten).  Without it (and without
        ``writer``) the sweep stays in memory only.
    writer : SweepWriter, optional
        An already open writer (used by resume); ``frequencies`` must be the
        writer's missing indices.
    config : dict, optional
        The effective configuration, stored in the file.
    progress : callable, optional
        Called with a :class:`SweepProgress` after each frame.
    stop : threading.Event, optional
        When set (e.g. by a signal handler), the frame in flight is finished and
        written, the file is marked ``aborted``, and :class:`CaptureInterrupted`
        is raised.
    buckets : int, optional
        Buckets per frame (4, or 8 on a protocol 1.1 board); default: as the
        camera is set.  The file stores raw as (F, N, H, W).
    phase_shift_steps : int, optional
        Phase shift at every frequency, PLL steps (:meth:`Camera.set_phase_shift
        <mpitof.driver.Camera.set_phase_shift>`); default: as the camera is set.
        Each frame records its steps and radians.
    roi : (int, int, int, int), optional
        Read out only the window ``(x0, x1, y0, y1)`` of the sensor, in sensor
        pixels, half-open (:meth:`Camera.set_roi <mpitof.driver.Camera.set_roi>`,
        protocol 1.2): raw is then (F, N, y1 - y0, x1 - x0) and the file records
        the window as ``/entry@roi``.  Default: as the camera is set (the whole
        sensor unless ``set_roi`` was called).
    auto_exposure : ExposureChoice, optional
        How :func:`~mpitof.capture.exposure.auto_exposure` chose
        ``integration_time_us``: stored in a new file as ``/entry@auto_exposure``
        and in the metadata.  A frame that still comes back saturated is kept
        like any other (the solver leaves its saturated samples out).

    Returns
    -------
    Sweep
        The frames captured in this run (for a resumed file: load it with
        :func:`load_sweep` to get all of them).

    Raises
    ------
    SettingError
        If the plan is outside the board's limits, the board does not sample
        ``buckets``, the phase shift is beyond the PLL's reach at a frequency of
        the plan, or the window is empty, outside the sensor or needs a newer
        firmware (all checked before capturing, in one line each).
    CaptureInterrupted
        If ``stop`` was set; the file keeps every frame captured and is ``aborted``.
    DeviceError, StorageError
        On device or disk failure; the file keeps every frame captured before, and
        is marked ``aborted`` where the disk still allows it.
    """
    indices = [int(n) for n in frequencies]
    check_plan(camera, indices, integration_time_us)
    if roi is not None:
        camera.set_roi(roi)
    if buckets is not None or phase_shift_steps is not None:
        prepare_sampling(camera, indices, buckets, phase_shift_steps)
    device = _device_metadata(camera)
    source = _source(device)
    if writer is None and path is not None:
        writer = open_sweep_writer(camera, indices, integration_time_us, path, config, auto_exposure=auto_exposure)
    frames: list[Any] = []
    status = STATUS_ABORTED
    try:
        stream = camera.frames(indices, integration_time_us)
        try:
            for frame in stream:
                if writer is not None:
                    writer.write_frame(frame)
                frames.append(frame)
                if progress is not None:
                    progress(SweepProgress(len(frames), len(indices), frame, writer.path if writer else None))
                if stop is not None and stop.is_set() and len(frames) < len(indices):
                    break
        finally:
            close = getattr(stream, "close", None)
            if close is not None:
                close()
        if len(frames) == len(indices):
            status = STATUS_COMPLETE if writer is None or writer.captured.all() else STATUS_IN_PROGRESS
    finally:
        if writer is not None:
            try:
                writer.finish(status)
            except StorageError:
                writer.close()
                if status == STATUS_COMPLETE:
                    raise
    metadata = {
        "status": status,
        "source": source,
        "device": device,
        "config": config or {},
        "missing_indices": [] if status == STATUS_COMPLETE else indices[len(frames):],
    }
    if auto_exposure is not None:
        metadata["auto_exposure"] = auto_exposure.to_dict()
    sweep = _frames_to_sweep(frames, metadata, writer.path if writer else None)
    if status != STATUS_COMPLETE:
        where = f"; resume with: mpitof capture --resume {writer.path}" if writer else ""
        raise CaptureInterrupted(
            f"capture interrupted after {len(frames)} of {len(indices)} frames{where}"
        )
    return sweep


def resume_sweep(
    camera: Any,
    path: str | Path,
    *,
    progress: ProgressCallback | None = None,
    stop: threading.Event | None = None,
    allow_other_board: bool = False,
) -> Sweep:
    """Capture only the frequencies an aborted or incomplete sweep file lacks.

    The integration time is the one the file was planned with.  The device must be
    of the same kind (emulator or hardware) as the one that started the file, and
    the same board (serial number) unless ``allow_other_board``.

    Returns
    -------
    Sweep
        The whole sweep, loaded from the completed file.
    """
    writer, missing, integration = reopen_sweep_writer(camera, path, allow_other_board=allow_other_board)
    if not missing:  # every frame was on disk; only the final status was missing
        writer.finish(STATUS_COMPLETE)
        return load_sweep(path)
    run_sweep(camera, missing, integration, writer=writer, progress=progress, stop=stop)
    return load_sweep(path)


def camera_sweep(
    camera: Any,
    frequencies: int | str | Sequence[int] = 77,
    integration_time_us: float | str | None = None,
    *,
    path: str | Path | None = None,
    progress: ProgressCallback | None = None,
    stop: threading.Event | None = None,
    config: dict[str, Any] | None = None,
    buckets: int | None = None,
    phase_shift_steps: int | None = None,
    roi: tuple[int, int, int, int] | None = None,
) -> Sweep:
    """The body of :meth:`Camera.sweep <mpitof.driver.Camera.sweep>`.

    Parameters
    ----------
    frequencies : int, str or sequence of int
        A count N (indices 1..N), a specification string (``"3:40"``,
        ``"1,2,5,9"``) or explicit indices.
    integration_time_us : float or "auto", optional
        Default: the paper's 47 ms.  ``"auto"``: chosen by
        :func:`~mpitof.capture.exposure.auto_exposure` from a short pre-exposure
        (its frames are not part of the sweep), which the file records as
        ``/entry@auto_exposure`` and the sweep's metadata as ``auto_exposure``.
    path : path-like, optional
        Write a crash-safe sweep file there (it must not exist).
    progress : callable, optional
        Called with a :class:`SweepProgress` after each frame.
    buckets, phase_shift_steps : int, optional
        As :func:`run_sweep` takes them.
    roi : (int, int, int, int), optional
        The readout window ``(x0, x1, y0, y1)``, as :func:`run_sweep` takes it.
    """
    from mpitof.config import parse_frequencies
    from mpitof.constants import DEFAULT_INTEGRATION_TIME_US
    from mpitof.errors import ConfigError

    top = int(camera.info.max_frequency_index)
    try:
        if isinstance(frequencies, (int, str)) and not isinstance(frequencies, bool):
            indices = parse_frequencies(str(frequencies), max_index=top)
        else:
            indices = [int(n) for n in frequencies]
    except ConfigError as exc:
        raise SettingError(str(exc)) from None
    choice = None
    if roi is not None:  # before a pre-exposure, so that it meters the window's pixels
        camera.set_roi(roi)
    if isinstance(integration_time_us, str):
        if integration_time_us.strip().lower() != "auto":
            raise SettingError(
                f"integration_time_us must be a number of microseconds or 'auto', got {integration_time_us!r}"
            )
        check_plan(camera, indices, float(camera.info.min_integration_time_us))
        if buckets is not None or phase_shift_steps is not None:  # the pre-exposure samples as the sweep will
            prepare_sampling(camera, indices, buckets, phase_shift_steps)
        from mpitof.capture.exposure import auto_exposure

        choice = auto_exposure(camera, indices)
        t_us = choice.integration_time_us
    else:
        t_us = DEFAULT_INTEGRATION_TIME_US if integration_time_us is None else float(integration_time_us)
    return run_sweep(
        camera, indices, t_us, path=path, progress=progress, stop=stop, config=config,
        buckets=buckets, phase_shift_steps=phase_shift_steps, auto_exposure=choice, roi=roi,
    )
