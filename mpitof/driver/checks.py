"""The checks of every argument a :class:`~mpitof.driver.camera.Camera` takes, before anything is sent.

Each function raises :class:`~mpitof.errors.SettingError` naming the allowed range
(from the board's identity, :class:`~mpitof.driver.models.CameraInfo`) and returns
the value in the type the driver sends.  Out-of-range values are refused, never
clamped.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

from mpitof import errors
from mpitof.driver.models import CameraInfo


def check_number(name: str, value: Any, lo: float, hi: float, *, low_open: bool = False) -> None:
    """``value`` must be a finite real in ``[lo, hi]`` (``(lo, hi]`` with ``low_open``)."""
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = (lo < value if low_open else lo <= value) and value <= hi
    if not ok:
        bracket = "(" if low_open else "["
        raise errors.SettingError(f"{name} must be a number in {bracket}{lo:g}, {hi:g}], got {value!r}")


def check_uint(name: str, value: Any, hi: int) -> None:
    """``value`` must be an integer in ``0..hi``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not 0 <= int(value) <= hi:
        raise errors.SettingError(f"{name} must be an integer in 0..{hi}, got {value!r}")


def check_index(info: CameraInfo, index: Any) -> int:
    """A frequency index in the board's range."""
    if isinstance(index, bool) or not isinstance(index, numbers.Integral):
        raise errors.SettingError(f"frequency index must be an integer, got {index!r}")
    lo, hi = info.min_frequency_index, info.max_frequency_index
    n = int(index)
    if not lo <= n <= hi:
        raise errors.SettingError(f"frequency index {n} is outside the board's range {lo}..{hi}")
    return n


def check_integration(info: CameraInfo, us: Any) -> float:
    """An integration time in the board's range, microseconds."""
    if isinstance(us, bool) or not isinstance(us, numbers.Real):
        raise errors.SettingError(f"integration time must be a number of microseconds, got {us!r}")
    lo, hi = info.min_integration_time_us, info.max_integration_time_us
    value = float(us)
    if not (math.isfinite(value) and lo <= value <= hi):
        raise errors.SettingError(
            f"integration time {value:g} us is outside the board's range {lo:g}..{hi:g} us"
        )
    return value


def needs_minor_1(info: CameraInfo, feature: str, minor: str = "1.1") -> errors.SettingError:
    """The refusal of a protocol 1.1 (or ``minor``) feature by an older board, in one line."""
    return errors.SettingError(
        f"board firmware speaks protocol {info.protocol_version}; {feature} needs {minor} — update the firmware"
    )


def check_roi(info: CameraInfo, roi: Any) -> tuple[int, int, int, int] | None:
    """A readout window ``(x0, x1, y0, y1)`` inside the sensor, half-open; None for all of it.

    The whole sensor given as a window is returned as None.  A window smaller than
    the sensor needs a board with protocol 1.2's readout window.
    """
    if roi is None:
        return None
    try:
        values = tuple(roi)
    except TypeError:
        values = ()
    if len(values) != 4 or any(isinstance(v, bool) or not isinstance(v, numbers.Integral) for v in values):
        raise errors.SettingError(f"region of interest must be 4 integers (x0, x1, y0, y1), got {roi!r}")
    x0, x1, y0, y1 = (int(v) for v in values)
    for axis, start, stop in (("x", x0, x1), ("y", y0, y1)):
        if stop <= start:
            raise errors.SettingError(
                f"region of interest {x0}:{x1},{y0}:{y1} is empty along {axis} ({start}:{stop}); "
                f"give {axis}0 < {axis}1"
            )
    if not (0 <= x0 and x1 <= info.width and 0 <= y0 and y1 <= info.height):
        raise errors.SettingError(
            f"region of interest {x0}:{x1},{y0}:{y1} is outside the {info.width}x{info.height} sensor "
            f"(x in 0:{info.width}, y in 0:{info.height})"
        )
    if (x0, x1, y0, y1) == (0, info.width, 0, info.height):
        return None
    if not info.window:
        raise needs_minor_1(info, "a region of interest", "1.2")
    return (x0, x1, y0, y1)


def check_buckets(info: CameraInfo, n: Any) -> int:
    """A bucket count the board samples (IDENTIFY's ``bucket_counts``)."""
    if isinstance(n, bool) or not isinstance(n, numbers.Integral):
        raise errors.SettingError(f"bucket count must be an integer, got {n!r}")
    count = int(n)
    if count in info.bucket_counts:
        return count
    if not info.buckets_settable:
        raise needs_minor_1(info, f"{count}-bucket sampling")
    allowed = ", ".join(str(c) for c in info.bucket_counts)
    raise errors.SettingError(f"{count} buckets not allowed (allowed: {allowed})")


def check_phase_steps(info: CameraInfo, steps: Any) -> int:
    """A phase shift in PLL steps: an integer >= 0 that fits the register.

    Its range at a frequency, ``0 .. 8 C - 1``, is checked once that frequency's
    ``C`` is known (:func:`phase_reach` words the refusal).
    """
    if isinstance(steps, bool) or not isinstance(steps, numbers.Integral) or int(steps) < 0:
        raise errors.SettingError(f"phase shift must be an integer number of PLL steps >= 0, got {steps!r}")
    k = int(steps)
    if k and not info.phase_shift:
        raise needs_minor_1(info, "phase shift")
    if k > 0xFFFF:
        raise errors.SettingError(f"phase shift {k} steps is beyond any PLL's reach (0..65535)")
    return k


def phase_reach(steps: int, index: int, per_period: int) -> errors.SettingError:
    """The refusal of ``steps`` at frequency index ``index`` (as the board words it)."""
    return errors.SettingError(
        f"phase shift {steps} steps is beyond the PLL's reach at n={index} "
        f"(0..{per_period - 1} steps of 2pi/{per_period})"
    )
