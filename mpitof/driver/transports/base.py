"""The transport interface: a byte stream between the host and one board.

A transport moves bytes and nothing else: framing and CRCs live in
:mod:`mpitof.protocol`, retries in :mod:`mpitof.driver.session` and
:mod:`mpitof.driver.recovery`.  Only the modules in this package import ``serial``
or ``usb``.
"""

from __future__ import annotations

import abc
from collections.abc import Callable

from mpitof.retry import Backoff, retry


class Transport(abc.ABC):
    """A bidirectional byte stream to one board.

    Implementations: :mod:`.serial_port` (pyserial: ttys, ptys, ``socket://``),
    :mod:`.usb_bulk` (pyusb bulk endpoints), :mod:`.inprocess` (direct link to an
    emulator object).
    """

    #: The URL this transport was opened from, for messages and file metadata.
    url: str = ""
    #: Called once when the transport closes (e.g. to stop an emulator server it owns).
    _on_close: list[Callable[[], None]]

    @abc.abstractmethod
    def write(self, data: bytes) -> None:
        """Send all of ``data`` or raise :class:`~mpitof.errors.TransportError`."""

    @abc.abstractmethod
    def read_exact(self, n: int, timeout_s: float) -> bytes:
        """Return exactly ``n`` bytes.

        Raises
        ------
        TransportTimeout
            If fewer than ``n`` bytes arrived within ``timeout_s`` seconds.  The bytes
            that did arrive are discarded, never returned as data.
        TransportError
            If the link failed.
        """

    @abc.abstractmethod
    def discard_input(self) -> int:
        """Drop every byte already received and not yet read; return how many."""

    def reconnect(self) -> None:
        """Re-open the link after a disconnect (USB re-enumeration, port re-open).

        Raises :class:`~mpitof.errors.DeviceNotFound` if the device is still gone.
        The default cannot reconnect and raises :class:`~mpitof.errors.TransportError`.
        """
        from mpitof.errors import TransportError

        raise TransportError(f"{self.url}: this transport cannot reconnect")

    @abc.abstractmethod
    def close(self) -> None:
        """Release the port or device.  Idempotent."""

    def __enter__(self) -> "Transport":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run_on_close(self) -> None:
        """Call (once) what the transport was told to run when it closes."""
        callbacks, self._on_close = getattr(self, "_on_close", []), []
        for callback in callbacks:
            callback()


#: Seconds between attempts while a vanished device is waited for.
RECONNECT_POLL_S = 0.05

#: How a transport waits for a device that vanished (a board that reset, a cable
#: pulled and plugged again) to come back: a fixed 50 ms poll, since re-enumeration
#: takes a fraction of a second and nothing is gained by waiting longer; the
#: deadline is the caller's ``timeout_s``.
DEVICE_REAPPEAR = Backoff(first_s=RECONNECT_POLL_S, factor=1.0)


def retry_while_missing(connect: Callable[[], None], timeout_s: float) -> None:
    """Call ``connect`` until it stops raising :class:`~mpitof.errors.DeviceNotFound`,
    for at most ``timeout_s`` seconds (at least once); then let the error through."""
    from mpitof.errors import DeviceNotFound

    retry(connect, DEVICE_REAPPEAR.with_timeout(timeout_s), retry_on=DeviceNotFound)
