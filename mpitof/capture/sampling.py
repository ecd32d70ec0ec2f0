"""What a sweep asks of the board's sampling: its bucket count and phase shift.

Owns :func:`prepare_sampling`, which sets both on the camera and checks that the
phase shift is within the PLL's reach at every frequency of the plan, before a
file is created or a frame captured, :func:`sampling_of`, what the camera
samples now (a camera without the protocol 1.1 settings samples 4 buckets,
unshifted), and :func:`roi_of` and :func:`file_roi_of`, the readout window
(protocol 1.2) of a camera and of a sweep file.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from mpitof.errors import SettingError


def sampling_of(camera: Any) -> tuple[int, int]:
    """(buckets, phase shift steps) the camera is set to."""
    info = getattr(camera, "info", None)
    buckets = getattr(camera, "buckets", getattr(info, "buckets", 4))
    return int(buckets), int(getattr(camera, "phase_shift_steps", 0))


def roi_of(camera: Any) -> tuple[int, int, int, int] | None:
    """The readout window the camera is set to, ``(x0, x1, y0, y1)``; None: the whole sensor."""
    roi = getattr(camera, "roi", None)
    return None if roi is None else (int(roi[0]), int(roi[1]), int(roi[2]), int(roi[3]))


def file_roi_of(attrs: Any) -> tuple[int, int, int, int] | None:
    """The readout window a sweep file's ``/entry`` attributes record (``@roi``); None: the whole sensor."""
    if "roi" not in attrs:
        return None
    values = [int(v) for v in attrs["roi"]]
    return (values[0], values[1], values[2], values[3])


def prepare_sampling(
    camera: Any, indices: Sequence[int], buckets: int | None, phase_shift_steps: int | None
) -> tuple[int, int]:
    """Set the bucket count and phase shift a sweep asks for; return what the camera samples.

    ``None`` leaves a setting as the camera has it.  A non-zero phase shift is
    checked at every frequency of the plan (each programmed once), so that a
    shift beyond the PLL's reach at any of them is refused before capturing; the
    camera is then left unshifted.

    Raises
    ------
    SettingError
        If the board does not sample ``buckets``, a phase shift is beyond the PLL's
        reach at a frequency of the plan, or the board's firmware speaks protocol
        1.0 and either is asked for (the message says so in one line).
    """
    if buckets is not None:
        camera.set_buckets(buckets)
    if phase_shift_steps is not None:
        camera.set_phase_shift(phase_shift_steps)
        if phase_shift_steps:
            try:
                for n in dict.fromkeys(int(i) for i in indices):
                    camera.set_frequency(n)  # writes the shift again, or refuses it
            except SettingError:
                camera.set_phase_shift(0)
                raise
    return sampling_of(camera)
