"""Clocks for the emulated board: simulated (tests never sleep) or real time.

The board reads the time from its clock, and never from :mod:`time` directly.  With a
:class:`SimulatedClock` a wait costs no wall-clock time: the clock jumps to the end
of it.  With a :class:`RealTimeClock` a 47 ms exposure takes 47 ms.
"""

from __future__ import annotations

import threading
import time

from mpitof.errors import SettingError


class SimulatedClock:
    """A clock that only moves when told to, and then instantly.

    Parameters
    ----------
    start_s : float, optional
        Initial time, seconds (>= 0).

    Notes
    -----
    It is safe to share between threads (a server thread and a test thread).
    """

    #: True: waiting costs no wall-clock time.
    simulated = True

    def __init__(self, start_s: float = 0.0):
        if not start_s >= 0.0:
            raise SettingError(f"start_s must be >= 0, got {start_s}")
        self._now = float(start_s)
        self._lock = threading.Lock()

    def now(self) -> float:
        """Current time, seconds."""
        with self._lock:
            return self._now

    def sleep(self, seconds: float) -> None:
        """Advance the clock by ``seconds`` (>= 0) at once.

        Raises
        ------
        SettingError
            If ``seconds`` is negative or not a number.
        """
        if not seconds >= 0.0:
            raise SettingError(f"cannot sleep {seconds} s: must be >= 0")
        with self._lock:
            self._now += float(seconds)

    def advance_to(self, t: float) -> None:
        """Move the clock forward to ``t`` (a time in the past is ignored)."""
        with self._lock:
            if t > self._now:
                self._now = float(t)

    def __repr__(self) -> str:
        return f"SimulatedClock(now={self.now():.6f})"


class RealTimeClock:
    """The monotonic wall clock; waits really sleep.

    Parameters
    ----------
    start_s : float, optional
        The time :meth:`now` reports at construction, seconds.
    """

    #: False: waiting takes real time.
    simulated = False

    def __init__(self, start_s: float = 0.0):
        self._origin = time.monotonic() - float(start_s)

    def now(self) -> float:
        """Seconds since construction (plus ``start_s``)."""
        return time.monotonic() - self._origin

    def sleep(self, seconds: float) -> None:
        """Sleep ``seconds`` (>= 0) of real time.

        Raises
        ------
        SettingError
            If ``seconds`` is negative or not a number.
        """
        if not seconds >= 0.0:
            raise SettingError(f"cannot sleep {seconds} s: must be >= 0")
        time.sleep(seconds)

    def advance_to(self, t: float) -> None:
        """Sleep until :meth:`now` reaches ``t`` (a time in the past returns at once)."""
        delay = t - self.now()
        if delay > 0:
            time.sleep(delay)

    def __repr__(self) -> str:
        return f"RealTimeClock(now={self.now():.6f})"


Clock = SimulatedClock | RealTimeClock
