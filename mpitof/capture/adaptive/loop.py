"""The stage loop of an adaptive sweep: capture a stage, ask the planner, repeat.

:func:`capture_stages` is the loop in memory; the file-backed sweep builds on it.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from mpitof.capture.adaptive.types import AdaptiveResult, Planner, StageDecision
from mpitof.capture.sweep import _device_metadata, _frames_to_sweep, _source, check_plan
from mpitof.constants import DEFAULT_INTEGRATION_TIME_US
from mpitof.errors import CaptureInterrupted

__all__ = ["capture_stages", "exposure_seconds"]


def exposure_seconds(frame: Any) -> float:
    """How long the board exposed one frame: its integration time x buckets / 4."""
    buckets = int(np.asarray(frame.buckets).shape[0])
    return float(frame.integration_time_us) * 1e-6 * buckets / 4.0


def capture_stages(
    camera: Any,
    planner: Planner,
    *,
    integration_time_us: float | None = None,
    stop: threading.Event | None = None,
) -> AdaptiveResult:
    """Run an adaptive sweep in memory: every stage the planner asks for.

    The capture time it counts (and gives the planner) is the exposure time of
    the frames captured plus the host's time between stages (decomposing and
    planning), when the board waits: the time the sweep would take on a board.

    Raises
    ------
    CaptureInterrupted
        If ``stop`` was set (between frames).
    """
    t_us = float(
        integration_time_us
        if integration_time_us is not None
        else planner.settings.integration_time_us or DEFAULT_INTEGRATION_TIME_US
    )
    frames: list[Any] = []
    stages: list[StageDecision] = []
    # The device record lets the planner match a calibration to the frames.
    device = _device_metadata(camera)
    meta = {"source": _source(device), "device": device}
    elapsed = 0.0
    decision = planner.first_stage()
    while True:
        stages.append(decision)
        if decision.finished or not decision.frequencies:
            break
        check_plan(camera, list(decision.frequencies), t_us)
        stream = camera.frames(list(decision.frequencies), t_us)
        try:
            for frame in stream:
                frames.append(frame)
                elapsed += exposure_seconds(frame)
                if stop is not None and stop.is_set():
                    raise CaptureInterrupted(f"adaptive sweep interrupted after {len(frames)} frames")
        finally:
            stream.close()
        start = time.perf_counter()
        sweep = _frames_to_sweep(frames, {"status": "in_progress", **meta}, None)
        decision = planner.next_stage(sweep, stage=len(stages), elapsed_s=elapsed)
        elapsed += time.perf_counter() - start
    sweep = _frames_to_sweep(frames, {"status": "complete", **meta}, None)
    return AdaptiveResult(sweep=sweep, stages=tuple(stages), decomposition=planner.decomposition, elapsed_s=elapsed)
