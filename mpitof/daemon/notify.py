"""systemd's notification protocol (``sd_notify``) with a plain datagram socket.

A service of ``Type=notify`` tells systemd that it is ready (``READY=1``), what it
is doing (``STATUS=...``), that it is alive (``WATCHDOG=1``, at least every
``WATCHDOG_USEC`` microseconds) and that it is stopping (``STOPPING=1``), by
sending datagrams to the ``AF_UNIX`` socket named in ``$NOTIFY_SOCKET`` (a leading
``@`` means the abstract namespace).  Outside systemd the variable is unset and
every call does nothing.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping


class Notifier:
    """Sends ``KEY=VALUE`` lines to systemd; a no-op when ``$NOTIFY_SOCKET`` is unset.

    Parameters
    ----------
    environ : mapping, optional
        Where ``NOTIFY_SOCKET``, ``WATCHDOG_USEC`` and ``WATCHDOG_PID`` are read
        (default ``os.environ``).
    """

    def __init__(self, environ: Mapping[str, str] | None = None):
        env = os.environ if environ is None else environ
        address = env.get("NOTIFY_SOCKET") or None
        if address is not None and address.startswith("@"):
            address = "\0" + address[1:]
        self._address = address
        self._sock: socket.socket | None = None
        self.watchdog_interval_s = _watchdog_interval_s(env)

    @property
    def enabled(self) -> bool:
        """Whether a notification socket was given."""
        return self._address is not None

    def notify(self, **fields: str | int) -> bool:
        """Send ``FIELD=value`` lines in one datagram (``notify(READY=1, STATUS="...")``).

        Returns
        -------
        bool
            False when disabled or when the datagram could not be sent (systemd
            gone, or its queue full); notifications never raise or block.
        """
        if self._address is None:
            return False
        text = "\n".join(f"{key}={_one_line(value)}" for key, value in fields.items())
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                # Never wait: a reader that does not keep up must not stall the daemon
                # (the notification is dropped instead).
                self._sock.setblocking(False)
            self._sock.sendto(text.encode(), self._address)
        except OSError:
            return False
        return True

    def close(self) -> None:
        """Close the socket.  Idempotent."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _one_line(value: str | int) -> str:
    return str(value).replace("\n", " ")


def _watchdog_interval_s(env: Mapping[str, str]) -> float | None:
    """Half of ``WATCHDOG_USEC`` in seconds, if the watchdog is meant for this process."""
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid and pid.strip() != str(os.getpid()):
        return None
    try:
        value = int(usec)
    except ValueError:
        return None
    return value / 2e6 if value > 0 else None
