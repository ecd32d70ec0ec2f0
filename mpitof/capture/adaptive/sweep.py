"""Adaptive sweeps on disk: the stage loop writing a crash-safe file, and its resume.

:func:`adaptive_sweep` creates one slot per candidate frequency up front, then runs
the planner's stages (:mod:`mpitof.capture.adaptive.loop` is the same loop in
memory), writing each frame with its capture order and stage, and each decision
into the file's stage log as it is made.  When the plan finishes, the slots it never
captured are marked skipped and the reason is recorded: the file is ``complete``
(also when a budget ended it).  An interrupt or a device or disk fault leaves it
``aborted`` with every frame captured; :func:`resume_adaptive_sweep` finishes it.
The layout is in ``docs/file-format.md`` ("Adaptive sweeps").
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mpitof.capture.adaptive.loop import exposure_seconds
from mpitof.capture.adaptive.types import AdaptiveResult, AdaptiveSettings, Planner, StageDecision
from mpitof.capture.fileformat import STAGE_LOG_ROW_BYTES, STATUS_ABORTED, STATUS_COMPLETE
from mpitof.capture.reader import Sweep, load_sweep
from mpitof.capture.store import SweepWriter
from mpitof.capture.sweep import (
    ProgressCallback,
    SweepProgress,
    _device_metadata,
    _frames_to_sweep,
    _source,
    check_plan,
    open_sweep_writer,
    reopen_sweep_writer,
)
from mpitof.constants import DEFAULT_INTEGRATION_TIME_US
from mpitof.errors import CaptureInterrupted, SettingError, StorageError

__all__ = ["adaptive_sweep", "resume_adaptive_sweep"]


@dataclasses.dataclass(frozen=True)
class _StoredFrame:
    """A frame read back from the file, with the attributes a captured frame has."""

    buckets: np.ndarray
    frequency_index: int
    frequency_hz: float
    integration_time_us: float
    frame_counter: int
    timestamp_s: float
    temperature_c: float
    phase_shift_steps: int
    phase_shift_rad: float


def _stored_frames(sweep: Sweep) -> list[_StoredFrame]:
    assert sweep.phase_shift_steps is not None and sweep.phase_shift_rad is not None
    return [
        _StoredFrame(
            buckets=sweep.raw[i],
            frequency_index=int(sweep.frequency_index[i]),
            frequency_hz=float(sweep.frequency_hz[i]),
            integration_time_us=float(sweep.integration_time_us[i]),
            frame_counter=int(sweep.frame_counter[i]),
            timestamp_s=float(sweep.timestamp_s[i]),
            temperature_c=float(sweep.temperature_c[i]),
            phase_shift_steps=int(sweep.phase_shift_steps[i]),
            phase_shift_rad=float(sweep.phase_shift_rad[i]),
        )
        for i in range(len(sweep))
    ]


def _candidates(settings: AdaptiveSettings, top: int) -> list[int]:
    """The slots of the file: the settings' candidates (default 1..top), ascending."""
    chosen = settings.candidates or tuple(range(1, int(top) + 1))
    return sorted({int(n) for n in chosen})


def _integration_us(settings: AdaptiveSettings) -> float:
    return float(settings.integration_time_us or DEFAULT_INTEGRATION_TIME_US)


def _make_planner(
    settings: AdaptiveSettings, camera: Any, calibration: Any, harmonics: str, amplitudes: str, t_us: float
) -> Planner:
    from mpitof.capture.adaptive.planner import AdaptivePlanner

    return AdaptivePlanner(
        settings,
        max_frequency_index=int(camera.info.max_frequency_index),
        calibration=calibration,
        harmonics=harmonics,
        amplitudes=amplitudes,
        integration_time_us=t_us,
    )


class _Run:
    """One run of the stage loop: the frames so far, the log, the clock and the file."""

    def __init__(
        self,
        camera: Any,
        planner: Planner,
        writer: SweepWriter | None,
        candidates: Sequence[int],
        integration_time_us: float,
        progress: ProgressCallback | None,
        stop: threading.Event | None,
    ) -> None:
        self.camera = camera
        self.planner = planner
        self.writer = writer
        self.candidates = set(int(n) for n in candidates)
        self.t_us = float(integration_time_us)
        self.progress = progress
        self.stop = stop
        self.frames: list[Any] = []
        self.stages: list[StageDecision] = []
        self.elapsed = 0.0
        # The device record lets the planner match a calibration to the frames.
        device = _device_metadata(camera)
        self.meta: dict[str, Any] = {"source": _source(device), "device": device}
        #: How auto-exposure chose the integration time (an ExposureChoice), if it did.
        self.auto_exposure: Any = None
        self.done_now = 0  # frames captured by this run
        self.total_now = 0  # frames this run has planned so far

    @property
    def captured(self) -> set[int]:
        return {int(f.frequency_index) for f in self.frames}

    def check(self, decision: StageDecision) -> None:
        """Refuse a decision that names a frequency outside the slots or one captured."""
        captured = self.captured
        for n in decision.frequencies:
            if int(n) not in self.candidates:
                raise SettingError(
                    f"stage {len(self.stages)} asks for frequency index {n}, which is not a candidate of this sweep"
                )
            if int(n) in captured:
                raise SettingError(f"stage {len(self.stages)} asks again for frequency index {n}, captured already")
        if len(set(decision.frequencies)) != len(decision.frequencies):
            raise SettingError(f"stage {len(self.stages)} names a frequency twice: {list(decision.frequencies)}")

    def log(self, decision: StageDecision) -> None:
        """Record a decision (in the file's stage log first, then in memory).

        A reason too long for a row of the log is shortened, in both.
        """
        self.check(decision)
        text = decision.to_json()
        excess = len(text.encode()) - STAGE_LOG_ROW_BYTES
        if excess > 0:
            reason = decision.reason.encode()[: max(len(decision.reason.encode()) - excess - 8, 0)]
            decision = dataclasses.replace(decision, reason=reason.decode(errors="ignore") + " ...")
            text = decision.to_json()
        if self.writer is not None:
            self.writer.log_stage(len(self.stages), text, self.elapsed)
        self.stages.append(decision)

    def capture(self, frequencies: Sequence[int], stage: int) -> None:
        """Capture ``frequencies`` as stage ``stage``, writing each frame as it arrives.

        Raises
        ------
        CaptureInterrupted
            If ``stop`` was set (after the frame in flight is written).
        """
        indices = [int(n) for n in frequencies]
        if not indices:
            return
        check_plan(self.camera, indices, self.t_us)
        self.total_now += len(indices)
        stream = self.camera.frames(indices, self.t_us)
        try:
            for frame in stream:
                if self.writer is not None:
                    self.writer.write_frame(frame, stage=stage)
                self.frames.append(frame)
                self.elapsed += exposure_seconds(frame)
                self.done_now += 1
                if self.progress is not None:
                    where = self.writer.path if self.writer is not None else None
                    self.progress(SweepProgress(self.done_now, self.total_now, frame, where))
                if self.stop is not None and self.stop.is_set():
                    where = f"; resume with: mpitof capture --resume {self.writer.path}" if self.writer else ""
                    raise CaptureInterrupted(
                        f"adaptive sweep interrupted in stage {stage} after {len(self.frames)} frames{where}"
                    )
        finally:
            close = getattr(stream, "close", None)
            if close is not None:
                close()

    def decide(self) -> StageDecision:
        """Ask the planner for the next stage, counting its time as capture time."""
        start = time.perf_counter()
        sweep = _frames_to_sweep(self.frames, {"status": "in_progress", **self.meta}, None)
        decision = self.planner.next_stage(sweep, stage=len(self.stages), elapsed_s=self.elapsed)
        self.elapsed += time.perf_counter() - start
        return decision

    def loop(self, decision: StageDecision) -> None:
        """Log ``decision``, capture its stage, and go on until the planner finishes."""
        while True:
            self.log(decision)
            if decision.finished or not decision.frequencies:
                return
            self.capture(decision.frequencies, len(self.stages) - 1)
            decision = self.decide()

    def finish(self, completed: bool) -> None:
        """Close the file: ``complete`` with the plan's end, else ``aborted``."""
        if self.writer is None:
            return
        last = self.stages[-1] if self.stages else None
        try:
            if completed and last is not None:
                self.writer.finish(STATUS_COMPLETE, adaptive_end=(last.reason, bool(last.budget_exhausted)))
            else:
                self.writer.finish(STATUS_ABORTED)
        except StorageError:
            self.writer.close()
            if completed:
                raise

    def result(self) -> AdaptiveResult:
        if self.writer is not None:
            sweep = load_sweep(self.writer.path)
        else:
            device = _device_metadata(self.camera)
            metadata = {
                "status": STATUS_COMPLETE,
                "source": _source(device),
                "device": device,
                "missing_indices": [],
                "adaptive": {
                    "settings": dataclasses.asdict(self.planner.settings),
                    "stages": [dataclasses.asdict(s) for s in self.stages],
                    "capture_order": [int(f.frequency_index) for f in self.frames],
                    "finished_reason": self.stages[-1].reason if self.stages else "",
                    "budget_exhausted": bool(self.stages[-1].budget_exhausted) if self.stages else False,
                },
            }
            if self.auto_exposure is not None:
                metadata["auto_exposure"] = self.auto_exposure.to_dict()
            sweep = _frames_to_sweep(self.frames, metadata, None)
        return AdaptiveResult(
            sweep=sweep, stages=tuple(self.stages), decomposition=self.planner.decomposition, elapsed_s=self.elapsed
        )


def adaptive_sweep(
    camera: Any,
    settings: AdaptiveSettings,
    *,
    path: str | Path | None = None,
    config: dict[str, Any] | None = None,
    calibration: Any = None,
    harmonics: str = "auto",
    amplitudes: str = "auto",
    progress: ProgressCallback | None = None,
    stop: threading.Event | None = None,
    planner: Planner | None = None,
    auto_exposure: Any = None,
    roi: tuple[int, int, int, int] | None = None,
) -> AdaptiveResult:
    """Capture an adaptive sweep: a first stage spanning the band, then the stages the
    planner asks for, until it finishes (target met, budget spent, nothing left).

    Parameters
    ----------
    camera : Camera
        An open camera.
    settings : AdaptiveSettings
        The target, the budgets, K, the candidate indices (default: every index of
        the board) and the integration time (default 47 ms).
    path : path-like, optional
        A new sweep file (never overwritten) with one slot per candidate, written
        crash-safely as the frames arrive (``docs/file-format.md``, "Adaptive
        sweeps").  Without it the sweep stays in memory.
    config : dict, optional
        The effective configuration, stored in the file.
    calibration : Calibration, optional
        Applied by the planner when it decomposes, with ``harmonics`` and
        ``amplitudes`` (as :func:`mpitof.capture.decompose.decompose_sweep` takes them).
    progress : callable, optional
        Called with a :class:`~mpitof.capture.sweep.SweepProgress` after each frame;
        its ``total`` is the frames planned so far (it grows with each stage).
    stop : threading.Event, optional
        When set, the frame in flight is finished and written, the file is marked
        ``aborted`` and :class:`~mpitof.errors.CaptureInterrupted` is raised.
    planner : Planner, optional
        Chooses the stages; default an
        :class:`~mpitof.capture.adaptive.planner.AdaptivePlanner` of ``settings``.
    auto_exposure : ExposureChoice, optional
        The integration time chosen by :func:`~mpitof.capture.exposure.auto_exposure`
        (recorded as ``/entry@auto_exposure``).  Without it, settings with
        ``auto_exposure`` and no ``integration_time_us`` run that pre-exposure first,
        over the candidates.
    roi : (int, int, int, int), optional
        Read out only this window of the sensor, ``(x0, x1, y0, y1)``
        (:meth:`Camera.set_roi <mpitof.driver.Camera.set_roi>`): the planner then
        decides for the window's pixels only, and the file records it as
        ``/entry@roi``.  Default: as the camera is set.

    Returns
    -------
    AdaptiveResult
        The sweep (with a file: as :func:`~mpitof.capture.reader.load_sweep` reads
        it back), every stage's decision, the planner's last decomposition (of every
        captured frame) and the capture time spent.

    Raises
    ------
    SettingError
        If the settings or the candidates are outside the board's limits (before
        anything is captured), or the planner finds the target unreachable (after
        the first stage: the file keeps its frames and is ``aborted``).
    CaptureInterrupted
        If ``stop`` was set; the file keeps every frame and is ``aborted``.
    DeviceError, StorageError
        On a device or disk fault; the frames written before stay in the file.
    """
    candidates = _candidates(settings, int(camera.info.max_frequency_index))
    if roi is not None:
        camera.set_roi(roi)
    if auto_exposure is None and settings.auto_exposure and settings.integration_time_us is None:
        from mpitof.capture.exposure import auto_exposure as choose

        check_plan(camera, candidates, float(camera.info.min_integration_time_us))
        auto_exposure = choose(camera, candidates)
    if auto_exposure is not None:
        settings = dataclasses.replace(
            settings, integration_time_us=float(auto_exposure.integration_time_us), auto_exposure=True
        )
    t_us = _integration_us(settings)
    check_plan(camera, candidates, t_us)
    if planner is None:
        planner = _make_planner(settings, camera, calibration, harmonics, amplitudes, t_us)
    writer = None
    if path is not None:
        stored = dataclasses.replace(planner.settings, candidates=tuple(candidates), integration_time_us=t_us)
        writer = open_sweep_writer(
            camera, candidates, t_us, path, config, adaptive_settings=stored.to_json(), auto_exposure=auto_exposure
        )
    run = _Run(camera, planner, writer, candidates, t_us, progress, stop)
    run.auto_exposure = auto_exposure
    completed = False
    try:
        run.loop(planner.first_stage())
        completed = True
    finally:
        run.finish(completed)
    return run.result()


def resume_adaptive_sweep(
    camera: Any,
    path: str | Path,
    *,
    calibration: Any = None,
    harmonics: str = "auto",
    amplitudes: str = "auto",
    progress: ProgressCallback | None = None,
    stop: threading.Event | None = None,
    allow_other_board: bool = False,
    planner: Planner | None = None,
) -> AdaptiveResult:
    """Finish an interrupted adaptive sweep file.

    The planner is rebuilt from the settings stored in the file (with the
    ``calibration`` given) and brought to where the sweep stopped: it is shown the
    frames of each finished stage, as it was during the capture, and its decisions
    are those of the log.  The interrupted stage's missing frequencies are captured
    first, then the loop goes on until the plan finishes.  No frame is captured
    twice; the file ends ``complete``.  The device must be of the same kind and the
    same board (unless ``allow_other_board``), as for
    :func:`~mpitof.capture.sweep.resume_sweep`.

    Parameters
    ----------
    planner : Planner, optional
        Replaces the rebuilt planner (it is brought up to date the same way).
    progress, stop
        As for :func:`adaptive_sweep`; ``progress`` counts this run's frames.

    Returns
    -------
    AdaptiveResult
        Every frame of the file, every stage's decision (the logged ones first)
        and the capture time spent in all runs.

    Raises
    ------
    StorageError
        If the file is complete, is not an adaptive sweep, or cannot be written.
    SweepLockedError, OtherBoardError
        As for :func:`~mpitof.capture.sweep.resume_sweep`.
    SettingError
        If the stored settings no longer fit the board, or the planner finds the
        target unreachable (the file stays ``aborted``, its frames kept).
    """
    path = Path(path)
    writer, _, t_us = reopen_sweep_writer(camera, path, allow_other_board=allow_other_board, adaptive=True)
    try:
        before = load_sweep(path)
        info = before.metadata["adaptive"]
        settings = AdaptiveSettings.from_json(json.dumps(info["settings"]))
        if planner is None:
            planner = _make_planner(settings, camera, calibration, harmonics, amplitudes, t_us)
    except BaseException:
        writer.finish(STATUS_ABORTED)
        raise
    run = _Run(camera, planner, writer, info["candidates"], t_us, progress, stop)
    completed = False
    try:
        stages = [StageDecision.from_json(json.dumps(row)) for row in info["stages"]]
        stage_of_frame = [int(k) for k in info["stage_of_frame"]]
        decision = _catch_up(run, stages, _stored_frames(before), stage_of_frame, info["stage_elapsed_s"])
        if decision is not None:
            run.loop(decision)
        completed = True
    finally:
        run.finish(completed)
    return run.result()


def _catch_up(
    run: _Run,
    stages: list[StageDecision],
    frames: list[_StoredFrame],
    stage_of_frame: list[int],
    stage_elapsed: list[float],
) -> StageDecision | None:
    """Bring a rebuilt planner and the run to the end of the stored log.

    Returns the decision to continue the loop with, or None when the run is
    finished (the logged stages are done, and the planner's decision after them
    has been logged and followed).
    """
    planner = run.planner
    if not stages:  # killed before the first decision reached the log
        return planner.first_stage()
    planner.first_stage()
    last = len(stages) - 1
    for s in range(1, last + 1):  # the planner sees each finished stage's frames, as it did
        before = [f for f, k in zip(frames, stage_of_frame, strict=True) if 0 <= k < s]
        sweep = _frames_to_sweep(before, {"status": "in_progress", **run.meta}, None)
        planner.next_stage(sweep, stage=s, elapsed_s=float(stage_elapsed[s]))
    run.frames = list(frames)
    run.stages = list(stages)
    run.elapsed = float(stage_elapsed[last]) + sum(
        exposure_seconds(f) for f, k in zip(frames, stage_of_frame, strict=True) if k == last
    )
    decision = stages[last]
    if decision.finished or not decision.frequencies:
        return None
    left = [int(n) for n in decision.frequencies if int(n) not in run.captured]
    run.capture(left, last)
    return run.decide()

