"""The phase-step sweep of the flat target: its frames, and how a board captures them.

A board whose firmware can delay its illumination against the pixel's reference
(in steps of its PLL's VCO, ``2 pi / steps_per_period`` rad of the fundamental)
lets the calibration turn every path by known phases without moving anything.
At each frequency :func:`capture_phase_steps` takes one frame per shift, spread
over one period and rounded to the PLL's step (the actual shifts are kept), plus
one *monitor* frame at the plan's highest frequency and no shift after each
frequency, so that a drift of the delay with temperature shows as a phase drift of
one frequency over the whole capture, and a few short *dark* exposures for the
offset of every pixel.  :class:`PhaseStepFrames` holds what it took, whatever the
camera: the estimation (:mod:`mpitof.calibration.stepfit`) works on it alone.

The camera needs ``set_frequency(n)``, ``capture_frame(n, us)``,
``set_phase_shift(steps)`` and ``phase_steps_per_period`` (an int for the
frequency set last, ``8 C`` on the Stratix III, or a callable of the index), as
:class:`mpitof.driver.Camera` has them on protocol 1.1 firmware;
:func:`supports_phase_steps` tells whether it can.  A shift holds over a change of
frequency, so the procedure ends it before each new frequency.  A frame that
reports the shift it was taken at (``phase_shift_rad``) is fitted at that shift.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from mpitof.errors import CalibrationError, CaptureInterrupted

#: Default number of phase shifts per frequency: orders 0, 1, -3, 5, ... -15 stay
#: distinct modulo 32.
DEFAULT_PHASE_STEPS = 32
#: Default number of short exposures for the offset map.
DEFAULT_DARK_FRAMES = 8
#: Integration time of the dark exposures, us (about one count of signal).
DARK_INTEGRATION_TIME_US = 1.0


@dataclasses.dataclass(frozen=True)
class PhaseStepFrames:
    """The frames of a phase-step sweep of the flat target, in capture order.

    Attributes
    ----------
    raw : (K, N, H, W) integer ndarray
        Bucket counts of every frame (N buckets).
    frequency_index : (K,) int64 ndarray
        Frequency index n of each frame.
    frequency_hz : (K,) float64 ndarray
        Frequency the board read back for it, Hz.
    phase_shift_rad : (K,) float64 ndarray
        The shift of the illumination actually applied, radians of the fundamental.
    temperature_c : (K,) float64 ndarray
        Board temperature of each frame, degrees Celsius (NaN when unknown).
    integration_time_us : float
        Integration time of the frames, microseconds.
    dark : (D, N, H, W) integer ndarray or None
        Short exposures (about 1 us) for the offset map; None when not taken.
    metadata : dict
        ``device`` (the board's record: serial number, firmware...) and ``source``.
    """

    raw: np.ndarray
    frequency_index: np.ndarray
    frequency_hz: np.ndarray
    phase_shift_rad: np.ndarray
    temperature_c: np.ndarray
    integration_time_us: float
    dark: np.ndarray | None = None
    metadata: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        raw = np.asarray(self.raw)
        if raw.ndim != 4 or raw.shape[1] < 3 or not np.issubdtype(raw.dtype, np.integer):
            raise CalibrationError(
                f"phase-step frames must be (K, N, H, W) integer counts with N >= 3, got {raw.dtype}{raw.shape}"
            )
        k = raw.shape[0]
        for name, dtype in (
            ("frequency_index", np.int64),
            ("frequency_hz", np.float64),
            ("phase_shift_rad", np.float64),
            ("temperature_c", np.float64),
        ):
            value = np.asarray(getattr(self, name), dtype=dtype)
            if value.shape != (k,):
                raise CalibrationError(f"phase-step {name} must have shape ({k},), got {value.shape}")
            object.__setattr__(self, name, value)
        if not (np.all(np.isfinite(self.frequency_hz)) and np.all(self.frequency_hz > 0)):
            raise CalibrationError("phase-step frequency_hz must be finite and > 0 Hz")
        if not np.all(np.isfinite(self.phase_shift_rad)):
            raise CalibrationError("phase-step phase_shift_rad must be finite")
        if self.dark is not None:
            dark = np.asarray(self.dark)
            if dark.ndim != 4 or dark.shape[1:] != raw.shape[1:] or not np.issubdtype(dark.dtype, np.integer):
                raise CalibrationError(
                    f"dark frames must be (D, {raw.shape[1]}, {raw.shape[2]}, {raw.shape[3]}) integer "
                    f"counts, got {dark.dtype}{dark.shape}"
                )
            object.__setattr__(self, "dark", dark)
        object.__setattr__(self, "raw", raw)

    @property
    def n_buckets(self) -> int:
        """N, buckets per frame."""
        return int(self.raw.shape[1])

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the frames."""
        return int(self.raw.shape[2]), int(self.raw.shape[3])


def phase_shift_plan(steps_per_period: int, count: int = DEFAULT_PHASE_STEPS) -> np.ndarray:
    """``count`` shifts spread over one period, rounded to the PLL's step.

    Parameters
    ----------
    steps_per_period : int
        PLL steps in one period of the fundamental (``8 C`` on the Stratix III), >= 1.
    count : int, optional
        Shifts wanted, >= 1.

    Returns
    -------
    steps : (P,) int64 ndarray
        Distinct step numbers in ``[0, steps_per_period)``, ascending; ``P <
        count`` when the period has fewer steps than shifts asked for.

    Raises
    ------
    CalibrationError
        If an argument is not a positive integer.
    """
    for name, value in (("steps_per_period", steps_per_period), ("count", count)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise CalibrationError(f"{name} must be an integer >= 1, got {value!r}")
    ideal = np.arange(int(count)) * (int(steps_per_period) / int(count))
    return np.unique(np.rint(ideal).astype(np.int64) % int(steps_per_period))


def supports_phase_steps(camera: Any) -> bool:
    """True when ``camera`` can shift its illumination (protocol 1.1 firmware).

    A camera whose ``info`` has a ``phase_shift`` flag (the board's IDENTIFY) is
    taken at its word; otherwise it needs ``set_phase_shift`` and
    ``phase_steps_per_period``.
    """
    if not callable(getattr(camera, "set_phase_shift", None)):
        return False
    flag = getattr(getattr(camera, "info", None), "phase_shift", None)
    if flag is not None:
        return bool(flag)
    return hasattr(camera, "phase_steps_per_period")


def _applied_shift(frame: Any, planned_rad: float) -> float:
    """The shift a frame reports it was taken at (protocol 1.1 frames), else the plan's."""
    value = getattr(frame, "phase_shift_rad", None)
    return float(value) if value is not None and math.isfinite(value) else planned_rad


def _steps_per_period(camera: Any, index: int) -> int:
    value = camera.phase_steps_per_period
    if callable(value):
        value = value(index)
    if not int(value) >= 1:
        raise CalibrationError(f"the board reports no phase steps at n={index}; it cannot shift its phase there")
    return int(value)


def capture_phase_steps(
    camera: Any,
    frequencies: Sequence[int],
    integration_time_us: float,
    *,
    phase_steps: int = DEFAULT_PHASE_STEPS,
    dark_frames: int = DEFAULT_DARK_FRAMES,
    monitor: bool = True,
    progress: Callable[[int, int], None] | None = None,
    stop: threading.Event | None = None,
) -> PhaseStepFrames:
    """Capture the phase-step sweep of the flat target.

    Parameters
    ----------
    camera : Camera-like
        Open camera that :func:`supports_phase_steps`.
    frequencies : sequence of int
        Frequency indices n, in capture order.
    integration_time_us : float
        Integration time of every frame but the dark ones, microseconds.
    phase_steps : int, optional
        Shifts per frequency (default 32), spread over one period.
    dark_frames : int, optional
        Exposures of :data:`DARK_INTEGRATION_TIME_US` for the offset map (0: none).
    monitor : bool, optional
        After each frequency, one frame at the highest frequency of the plan with no
        shift, for the temperature coefficient (default True).
    progress : callable, optional
        Called as ``progress(done, total)`` after every frame.
    stop : threading.Event, optional
        Set to stop after the frame in flight (raises :class:`CaptureInterrupted`).

    Returns
    -------
    PhaseStepFrames

    Raises
    ------
    CalibrationError
        If the camera cannot shift its phase, or the plan is empty.
    CaptureInterrupted
        If ``stop`` was set.
    DeviceError, SettingError
        As the camera raises them.
    """
    if not supports_phase_steps(camera):
        raise CalibrationError(
            "this board cannot shift its illumination phase (protocol 1.0 firmware); "
            "use the flat-target calibration (mpitof calibrate --phase-steps 0)"
        )
    plan = [int(n) for n in frequencies]
    if not plan:
        raise CalibrationError("the phase-step sweep has no frequencies")
    if isinstance(phase_steps, bool) or not isinstance(phase_steps, (int, np.integer)) or phase_steps < 4:
        raise CalibrationError(f"phase_steps must be an integer >= 4, got {phase_steps!r}")
    reference = max(plan)
    count = int(phase_steps)
    total = len(plan) * (count + (1 if monitor else 0)) + max(0, dark_frames)
    frames: list[Any] = []
    shifts: list[float] = []
    taken = [0]

    def take(index: int, us: float) -> Any:
        if stop is not None and stop.is_set():
            raise CaptureInterrupted(f"the phase-step calibration stopped after {taken[0]} of {total} frames")
        frame = camera.capture_frame(index, us)
        taken[0] += 1
        if progress is not None:
            progress(taken[0], total)
        return frame

    try:
        for n in plan:
            # A step is a fraction of the period of the frequency set, and a shift
            # holds over a change of frequency: end it, set the frequency, then shift.
            camera.set_phase_shift(0)
            camera.set_frequency(n)
            per_period = _steps_per_period(camera, n)
            for step in phase_shift_plan(per_period, count):
                camera.set_phase_shift(int(step))
                frame = take(n, integration_time_us)
                frames.append(frame)
                shifts.append(_applied_shift(frame, 2.0 * math.pi * int(step) / per_period))
            if monitor:
                camera.set_phase_shift(0)
                camera.set_frequency(reference)
                frames.append(take(reference, integration_time_us))
                shifts.append(0.0)
        camera.set_phase_shift(0)
        camera.set_frequency(plan[0])
        dark = [np.asarray(take(plan[0], DARK_INTEGRATION_TIME_US).buckets) for _ in range(max(0, dark_frames))]
    finally:
        try:
            camera.set_phase_shift(0)
        except Exception:  # noqa: BLE001 - leave the original error in charge
            pass
    meta = getattr(camera, "device_metadata", None)
    device = dict(meta()) if callable(meta) else {}
    return PhaseStepFrames(
        raw=np.stack([np.asarray(f.buckets) for f in frames]),
        frequency_index=np.array([f.frequency_index for f in frames]),
        frequency_hz=np.array([f.frequency_hz for f in frames]),
        phase_shift_rad=np.array(shifts),
        temperature_c=np.array([f.temperature_c for f in frames]),
        integration_time_us=float(np.median([f.integration_time_us for f in frames])),
        dark=np.stack(dark) if dark else None,
        metadata={"device": device, "source": "emulator" if device.get("source") == "emulator" else "hardware"},
    )
