"""Critical sections that a Ctrl-C or SIGTERM must not cut in half.

The ``mpitof`` command turns SIGINT and SIGTERM into :class:`KeyboardInterrupt`
from its first line on, so that every phase (start-up, opening the device,
decomposing) stops at once with exit code 130.  A few steps must not be cut in
half, such as writing a decomposition into a sweep file: they run inside
:func:`critical_section`.  A signal that arrives meanwhile is held, and raised as
:class:`KeyboardInterrupt` when the outermost section ends.

Library code only marks its sections; it never installs signal handlers (a
library may run in a worker thread, where it could not).  The handler that honours
the sections is :func:`raise_interrupt`, installed by the command.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Iterator
from typing import Any

_lock = threading.Lock()
_depth = 0
_pending: int | None = None
#: The last signal :func:`raise_interrupt` received, or None.
last_signal: int | None = None


@contextlib.contextmanager
def critical_section() -> Iterator[None]:
    """Hold SIGINT/SIGTERM (as handled by :func:`raise_interrupt`) until the block ends.

    Raises
    ------
    KeyboardInterrupt
        On leaving the outermost section, in the main thread, when a signal came in
        meanwhile (and the block itself raised nothing).
    """
    global _depth, _pending
    with _lock:
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            held = _pending if _depth == 0 else None
            if held is not None:
                _pending = None
    if held is not None and threading.current_thread() is threading.main_thread():
        raise KeyboardInterrupt(signal.Signals(held).name)


def raise_interrupt(signum: int, _frame: object = None) -> None:
    """Signal handler: raise :class:`KeyboardInterrupt` now, or when the running
    critical section ends.

    Python may run a handler inside a weakref callback or a ``__del__``, where an
    exception is lost (:func:`unraisable_hook` keeps it from being printed).  So until :func:`acknowledge` is
    called (by whoever handles the interrupt), the signal is delivered again every
    :data:`REDELIVERY_S` seconds.
    """
    global _pending, last_signal, _unacknowledged
    last_signal = signum
    with _lock:
        _unacknowledged = signum
        _start_redelivery()
        if _depth > 0:
            _pending = signum
            return
    raise KeyboardInterrupt(signal.Signals(signum).name)


#: Seconds between deliveries of a signal whose interrupt nobody acknowledged.
REDELIVERY_S = 0.5
_unacknowledged: int | None = None
_redelivery: threading.Thread | None = None


def acknowledge() -> None:
    """Say the interrupt was handled: stop delivering the signal again."""
    global _unacknowledged
    with _lock:
        _unacknowledged = None


def _start_redelivery() -> None:  # with _lock held
    global _redelivery
    if _redelivery is None or not _redelivery.is_alive():
        _redelivery = threading.Thread(target=_redeliver, name="mpitof-interrupt", daemon=True)
        _redelivery.start()


def _redeliver() -> None:
    import os
    import time

    while True:
        time.sleep(REDELIVERY_S)
        with _lock:
            signum = _unacknowledged
            held = _depth > 0
        if signum is None:
            return
        if not held:  # a held signal is raised when its section ends
            os.kill(os.getpid(), signum)


def unraisable_hook(unraisable: Any) -> None:
    """``sys.unraisablehook`` for the command: an interrupt raised where Python
    cannot raise it (a weakref callback, a ``__del__``, an atexit hook) is dropped
    silently, since it is delivered again (see :func:`raise_interrupt`); anything
    else goes to Python's own hook."""
    if isinstance(unraisable.exc_value, KeyboardInterrupt) and _unacknowledged is not None:
        return
    sys.__unraisablehook__(unraisable)


def signal_name() -> str:
    """``"SIGTERM"``, ``"SIGINT"``..., or ``"a signal"`` before any arrived."""
    return signal.Signals(last_signal).name if last_signal is not None else "a signal"


@contextlib.contextmanager
def stop_on_signals() -> Iterator[threading.Event]:
    """Turn SIGINT and SIGTERM into a stop request for the duration of the block.

    For front ends only (the CLI and the daemon client's ``capture``), which own
    the process's signals; library code never calls it.

    The first signal sets the returned event (the capture finishes the frame in
    flight, then stops cleanly); a second one raises KeyboardInterrupt at once.
    """
    stop = threading.Event()
    previous: dict[int, Any] = {}

    def handler(signum: int, _frame: Any) -> None:
        global last_signal
        last_signal = signum
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()
        print(
            f"\nmpitof: {signal.Signals(signum).name} received; finishing the frame in flight...",
            file=sys.stderr,
        )

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, handler)
    try:
        yield stop
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
