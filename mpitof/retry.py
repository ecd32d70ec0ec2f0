"""Retrying with backoff: one helper, and one named policy per use.

Every place that waits for something to come back calls :func:`retry` with a
:class:`Backoff` that says how long to wait between attempts and when to stop:

- the driver re-opening a link that failed inside a sweep
  (:func:`mpitof.driver.recovery.link_reopen_policy`: from ``backoff_s``, doubling,
  at most 1 s, until ``reconnect_timeout_s``);
- a transport waiting for a device that vanished to re-enumerate
  (:data:`mpitof.driver.transports.base.DEVICE_REAPPEAR`: every 50 ms until a deadline);
- the daemon re-opening its device, forever until it stops
  (:func:`mpitof.daemon.device.reopen_policy`, with the daemon's stop event).

The rule is the same everywhere: call; on an exception of ``retry_on`` wait the
next delay and call again; give up (re-raising the last exception) when the next
attempt would start after the policy's deadline.  Exceptions in ``fatal`` (and any
not in ``retry_on``) propagate at once.  With a ``stop`` event the waits end early
when it is set, and :func:`retry` raises :class:`RetryCancelled`.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable, Iterator
from typing import TypeVar

T = TypeVar("T")

__all__ = ["Backoff", "RetryCancelled", "retry"]


class RetryCancelled(Exception):
    """The ``stop`` event was set while :func:`retry` waited or before it called again."""


@dataclasses.dataclass(frozen=True)
class Backoff:
    """When to try again.

    The first wait is ``first_s``; each later one is ``factor`` times the last, at
    most ``max_s`` (a cap below ``first_s`` makes the later waits shorter than the
    first: a configured first pause is honoured as given).  ``timeout_s`` is the time from the first attempt after which no
    new attempt starts (``None``: never give up; only a ``stop`` event ends it).
    """

    first_s: float
    factor: float = 2.0
    max_s: float = math.inf
    timeout_s: float | None = None

    def __post_init__(self) -> None:
        if not (self.first_s >= 0 and math.isfinite(self.first_s)):
            raise ValueError(f"first_s must be a finite number >= 0, not {self.first_s!r}")
        if not self.factor >= 1:
            raise ValueError(f"factor must be >= 1, not {self.factor!r}")
        if not self.max_s > 0:
            raise ValueError(f"max_s must be > 0, not {self.max_s!r}")
        if self.timeout_s is not None and not self.timeout_s >= 0:
            raise ValueError(f"timeout_s must be >= 0 or None, not {self.timeout_s!r}")

    def delays(self) -> Iterator[float]:
        """The waits between attempts, without end."""
        delay = self.first_s
        while True:
            yield delay
            delay = min(delay * self.factor, self.max_s)

    def with_timeout(self, timeout_s: float | None) -> Backoff:
        """This policy with another deadline."""
        return dataclasses.replace(self, timeout_s=timeout_s)


def retry(
    attempt: Callable[[], T],
    policy: Backoff,
    *,
    retry_on: type[BaseException] | tuple[type[BaseException], ...],
    fatal: type[BaseException] | tuple[type[BaseException], ...] = (),
    on_retry: Callable[[BaseException, float], None] | None = None,
    stop: threading.Event | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], object] = time.sleep,
) -> T:
    """Call ``attempt`` until it returns, and return what it returned.

    Parameters
    ----------
    attempt : callable
        Called with no arguments; it is always called at least once.
    policy : Backoff
        The waits and the deadline.
    retry_on : exception type(s)
        What makes a new attempt worth it.
    fatal : exception type(s)
        Subclasses of ``retry_on`` that must propagate at once (a permission error
        is a "device not found" that waiting will not fix).
    on_retry : callable, optional
        Called as ``on_retry(exc, delay_s)`` before each wait (logging, status).
    stop : threading.Event, optional
        Waits end when it is set, and then :class:`RetryCancelled` is raised.
    clock, sleep
        The time source and the wait (without ``stop``); tests pass their own.
    """
    deadline = None if policy.timeout_s is None else clock() + policy.timeout_s
    delays = policy.delays()
    while True:
        if stop is not None and stop.is_set():
            raise RetryCancelled("stopped before the next attempt")
        try:
            return attempt()
        except fatal:
            raise
        except retry_on as exc:
            delay = next(delays)
            if deadline is not None and clock() + delay > deadline:
                raise
            if on_retry is not None:
                on_retry(exc, delay)
            if stop is not None:
                if stop.wait(delay):
                    raise RetryCancelled("stopped while waiting to try again") from exc
            else:
                sleep(delay)
