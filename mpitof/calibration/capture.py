"""Capturing the flat calibration target, on a board or on the emulator.

On a board the operator places the target; on the emulator the target is the
``flat`` scene, whose wall distance is a URL option (``emulator://flat?distance_m=2``).
:func:`capture_target` takes one sweep of it; :func:`capture_calibration` takes the
phase-step sweep when the board can shift its phase and that one sweep otherwise.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

from mpitof.calibration.phasestep import PhaseStepFrames, capture_phase_steps, supports_phase_steps
from mpitof.capture.reader import Sweep, load_sweep
from mpitof.capture.sweep import ProgressCallback, check_plan, run_sweep

#: The emulator's calibration target scene (``configs/scenes/flat.toml``).
TARGET_SCENE = "flat"
#: Its distance option.
TARGET_DISTANCE_OPTION = "distance_m"


def is_emulator_url(url: str) -> bool:
    """True for ``emulator://...`` and ``emulator+<transport>://...`` URLs."""
    return urlsplit(url.strip()).scheme.lower().split("+", 1)[0] == "emulator"


def emulator_target_url(url: str | None, distance_m: float) -> str | None:
    """The emulator URL that shows the flat target at ``distance_m``.

    Parameters
    ----------
    url : str or None
        The configured device.  None means the default emulator.
    distance_m : float
        Distance of the target, metres.

    Returns
    -------
    str or None
        ``emulator://flat?distance_m=D`` when ``url`` is None; ``url`` with its
        ``distance_m`` option set when it is an emulator URL of the ``flat`` scene;
        None otherwise (a board, or another emulated scene, is captured as it is).
    """
    if url is None:
        return f"emulator://{TARGET_SCENE}?{TARGET_DISTANCE_OPTION}={distance_m:g}"
    if not is_emulator_url(url):
        return None
    parts = urlsplit(url.strip())
    if parts.netloc.lower() != TARGET_SCENE:
        return None
    query = [(k, v) for k, v in parse_qsl(parts.query, keep_blank_values=True) if k != TARGET_DISTANCE_OPTION]
    query.append((TARGET_DISTANCE_OPTION, f"{distance_m:g}"))
    return urlunsplit((parts.scheme, parts.netloc, parts.path, urlencode(query), parts.fragment))


def capture_target(
    url: str,
    frequencies: Sequence[int],
    integration_time_us: float,
    *,
    path: str | Path | None = None,
    config: dict[str, Any] | None = None,
    progress: ProgressCallback | None = None,
    stop: threading.Event | None = None,
) -> Sweep:
    """Capture one sweep of the calibration target.

    Parameters
    ----------
    url : str
        Device URL (for the emulator, see :func:`emulator_target_url`).
    frequencies : sequence of int
        Frequency indices n, checked against the board's limits first.
    integration_time_us : float
        Integration time per frame, microseconds.
    path : path-like, optional
        Write the sweep to this new file too (crash-safe, like ``mpitof capture``).
    config, progress, stop
        As for :func:`mpitof.capture.sweep.run_sweep`.

    Returns
    -------
    Sweep
        The complete sweep (loaded back from ``path`` when one is given).

    Raises
    ------
    DeviceError, SettingError, StorageError, CaptureInterrupted
        As :func:`~mpitof.capture.sweep.run_sweep` raises them.
    """
    sweep = capture_calibration(
        url,
        frequencies,
        integration_time_us,
        phase_steps=0,
        path=path,
        config=config,
        progress=progress,
        stop=stop,
    )
    assert isinstance(sweep, Sweep)
    return sweep


def capture_calibration(
    url: str,
    frequencies: Sequence[int],
    integration_time_us: float,
    *,
    phase_steps: int,
    path: str | Path | None = None,
    config: dict[str, Any] | None = None,
    progress: ProgressCallback | None = None,
    stop: threading.Event | None = None,
) -> Sweep | PhaseStepFrames:
    """The phase-step sweep of the target when the board can take it, else one sweep.

    Parameters
    ----------
    url, frequencies, integration_time_us, path, config, progress, stop
        As for :func:`capture_target` (``path`` and ``progress`` serve the plain
        sweep only).
    phase_steps : int
        Shifts per frequency; 0 takes the plain sweep on any board.

    Returns
    -------
    Sweep or PhaseStepFrames
        The phase-step frames when ``phase_steps > 0`` and the board
        :func:`~mpitof.calibration.phasestep.supports_phase_steps` (protocol 1.1
        firmware), else the plain sweep.

    Raises
    ------
    DeviceError, SettingError, StorageError, CaptureInterrupted, CalibrationError
        As the capture raises them.
    """
    import mpitof

    with mpitof.open_camera(url) as camera:
        if phase_steps > 0 and supports_phase_steps(camera):
            check_plan(camera, list(frequencies), integration_time_us)
            return capture_phase_steps(
                camera, list(frequencies), integration_time_us, phase_steps=phase_steps, stop=stop
            )
        sweep = run_sweep(
            camera,
            list(frequencies),
            integration_time_us,
            path=path,
            config=config,
            progress=progress,
            stop=stop,
        )
    return load_sweep(path) if path is not None else sweep
