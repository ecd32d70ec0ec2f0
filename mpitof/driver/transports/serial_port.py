"""Serial transport: any port or URL that pyserial opens.

That covers real ports (``/dev/ttyUSB0``), pseudo-terminals (the emulator's
``emulator+pty://``) and pyserial's own URL handlers such as ``socket://host:port``.

pyserial's ``read(n)`` returns fewer than ``n`` bytes, without any error, when its
timeout expires.  :meth:`SerialTransport.read_exact` therefore loops until it has
all ``n`` bytes or the deadline has passed, and a short read becomes
:class:`~mpitof.errors.TransportTimeout`; it is never passed on as data.
"""

from __future__ import annotations

import errno
import time
from collections.abc import Callable, Iterable
from typing import Any

import serial

from mpitof.driver.transports.base import Transport, retry_while_missing
from mpitof.errors import (
    ConfigError,
    DeviceNotFound,
    DevicePermissionError,
    TransportError,
    TransportTimeout,
)

#: Baud rate of the board's serial line (docs/urls.md); ptys and sockets ignore it.
DEFAULT_BAUDRATE = 3_000_000
#: Longest single blocking read inside :meth:`SerialTransport.read_exact`, seconds.
#: The port's timeout stays fixed at this value (re-configuring a real port on
#: every read would cost a ``tcsetattr`` each time), so a read that times out
#: returns at most this much later than its deadline.
READ_SLICE_S = 0.02
#: How long a single ``write`` may block before it is a timeout, seconds.
DEFAULT_WRITE_TIMEOUT_S = 5.0
#: How long :meth:`SerialTransport.reconnect` keeps trying to re-open, seconds; by
#: default one attempt (the camera has its own retry and back-off policy).
DEFAULT_RECONNECT_TIMEOUT_S = 0.0

_UDEV_HINT = (
    "install the udev rule from configs/99-mpitof.rules and add yourself to the "
    "'plugdev' group (for a USB-serial adapter, the 'dialout' group)"
)


def _errno_of(exc: BaseException) -> int | None:
    """Return the errno behind a pyserial exception, looking through its context."""
    seen: BaseException | None = exc
    while seen is not None:
        code = getattr(seen, "errno", None)
        if isinstance(code, int):
            return code
        seen = seen.__cause__ or seen.__context__
    return None


def open_error(port: str, exc: BaseException) -> Exception:
    """Turn a failure to open ``port`` into the matching error of :mod:`mpitof.errors`.

    A missing port or a refused connection is :class:`DeviceNotFound`, a refused
    permission is :class:`DevicePermissionError` (naming the udev rule), anything
    else is :class:`TransportError` carrying the errno.
    """
    code = _errno_of(exc)
    if code in (errno.ENOENT, errno.ENODEV, errno.ENXIO, errno.ECONNREFUSED, errno.EHOSTUNREACH):
        return DeviceNotFound(f"no device at {port}: {exc}")
    if code in (errno.EACCES, errno.EPERM):
        return DevicePermissionError(f"permission denied opening {port}: {_UDEV_HINT}")
    if code in (errno.EBUSY, errno.EAGAIN, errno.EWOULDBLOCK):
        return TransportError(
            f"{port} is busy (another program has it open): {exc}", backend_error_code=code
        )
    return TransportError(f"cannot open {port}: {exc}", backend_error_code=code)


class SerialTransport(Transport):
    """A byte stream over a pyserial port.

    Parameters
    ----------
    port : str
        A device path (``/dev/ttyUSB0``, a pty) or any pyserial URL
        (``socket://127.0.0.1:7001``).
    baudrate : int
        Line speed in bit/s; ignored by ptys and sockets.
    url : str, optional
        The mpitof URL this transport was opened from (for messages); defaults to
        ``port``.
    write_timeout_s : float
        How long one :meth:`write` may block before it raises
        :class:`~mpitof.errors.TransportTimeout`.
    reconnect_timeout_s : float
        How long :meth:`reconnect` keeps trying to re-open the port.
    on_close : iterable of callables
        Called once, in order, after the port is closed (the emulator servers this
        transport owns).
    **serial_options
        Further keyword arguments for ``serial.serial_for_url`` (``rtscts``,
        ``xonxoff``, ...).

    Raises
    ------
    DeviceNotFound
        If there is no such port, or nothing listens at the socket address.
    DevicePermissionError
        If the operating system refuses access (udev rule not installed).
    TransportError
        If the port exists but cannot be opened for another reason.
    """

    def __init__(
        self,
        port: str,
        *,
        baudrate: int = DEFAULT_BAUDRATE,
        url: str | None = None,
        write_timeout_s: float = DEFAULT_WRITE_TIMEOUT_S,
        reconnect_timeout_s: float = DEFAULT_RECONNECT_TIMEOUT_S,
        on_close: Iterable[Callable[[], None]] = (),
        **serial_options: Any,
    ):
        if baudrate <= 0:
            raise ValueError(f"baudrate must be > 0, got {baudrate}")
        if write_timeout_s <= 0 or reconnect_timeout_s < 0:
            raise ValueError("write_timeout_s must be > 0 and reconnect_timeout_s >= 0")
        self.port = port
        self.url = url or port
        self._options: dict[str, Any] = dict(
            baudrate=baudrate,
            timeout=READ_SLICE_S,
            write_timeout=write_timeout_s,
            **serial_options,
        )
        if "://" not in port:
            # Refuse to share a real port with another program (flock on POSIX).
            self._options.setdefault("exclusive", True)
        self._reconnect_timeout_s = reconnect_timeout_s
        self._on_close = list(on_close)
        self._closed = False
        try:
            self._serial = self._open()
        except BaseException:
            self._run_on_close()
            raise

    # -- opening ---------------------------------------------------------------------

    def _open(self) -> serial.SerialBase:
        try:
            return serial.serial_for_url(self.port, **self._options)
        except (serial.SerialException, OSError) as exc:
            raise open_error(self.port, exc) from exc
        except ValueError as exc:  # pyserial: unknown URL protocol or a bad option value
            if "not known" in str(exc):
                raise DeviceNotFound(f"pyserial cannot open {self.port!r}: {exc}") from exc
            raise ConfigError(f"bad serial option for {self.port!r}: {exc}") from exc

    def _link_error(self, action: str, exc: BaseException) -> TransportError:
        return TransportError(
            f"{self.url}: {action} failed: {exc}", backend_error_code=_errno_of(exc)
        )

    def _check_open(self) -> None:
        if self._closed:
            raise TransportError(f"{self.url}: the transport is closed")

    # -- Transport -------------------------------------------------------------------

    def write(self, data: bytes) -> None:
        """Send all of ``data``.

        Raises
        ------
        TransportTimeout
            If the port accepted nothing for ``write_timeout_s``.
        TransportError
            If the port failed (unplugged adapter, closed pty or socket).
        """
        self._check_open()
        try:
            self._serial.write(data)
        except serial.SerialTimeoutException as exc:
            raise TransportTimeout(
                f"{self.url}: write of {len(data)} bytes timed out", backend_error_code=None
            ) from exc
        except (serial.SerialException, OSError) as exc:
            raise self._link_error("write", exc) from exc

    def read_exact(self, n: int, timeout_s: float) -> bytes:
        """Return exactly ``n`` bytes, waiting up to ``timeout_s`` seconds for them.

        Raises
        ------
        ValueError
            If ``n`` or ``timeout_s`` is negative.
        TransportTimeout
            If fewer than ``n`` bytes arrived in time; those bytes are dropped.
        TransportError
            If the port failed.
        """
        if n < 0 or timeout_s < 0:
            raise ValueError(f"n and timeout_s must be >= 0, got n={n}, timeout_s={timeout_s}")
        self._check_open()
        return self._read_exact(n, timeout_s)

    def _read_exact(self, n: int, timeout_s: float) -> bytes:
        deadline = time.monotonic() + timeout_s
        buffer = bytearray()
        while len(buffer) < n:
            try:
                buffer += self._serial.read(n - len(buffer))
            except (serial.SerialException, OSError) as exc:
                raise self._link_error("read", exc) from exc
            if len(buffer) < n and time.monotonic() >= deadline:
                raise TransportTimeout(
                    f"{self.url}: {len(buffer)} of {n} bytes arrived within {timeout_s:g} s"
                )
        return bytes(buffer)

    def discard_input(self) -> int:
        """Drop every byte already received and not yet read; return how many."""
        self._check_open()
        dropped = 0
        try:
            self._serial.timeout = 0  # non-blocking: take only what is there
            try:
                while chunk := self._serial.read(65536):
                    dropped += len(chunk)
            finally:
                self._serial.timeout = READ_SLICE_S
        except (serial.SerialException, OSError) as exc:
            raise self._link_error("discard", exc) from exc
        return dropped

    def reconnect(self) -> None:
        """Close and re-open the port, retrying for up to ``reconnect_timeout_s``.

        Raises
        ------
        DeviceNotFound
            If the port is still missing when the time is up.
        DevicePermissionError, TransportError
            If it reappeared but cannot be opened.
        """
        self._check_open()
        self._close_port()

        def reopen() -> None:
            self._serial = self._open()

        retry_while_missing(reopen, self._reconnect_timeout_s)

    def close(self) -> None:
        """Close the port, then stop whatever this transport owns.  Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._close_port()
        finally:
            self._run_on_close()

    def _close_port(self) -> None:
        # pyserial's socket:// handler skips closing its socket when shutdown()
        # fails, which it does once the peer has gone; close it here in that case.
        sock = getattr(self._serial, "_socket", None)
        try:
            self._serial.close()
        except (serial.SerialException, OSError):
            pass  # the port is gone anyway
        if sock is not None and sock.fileno() != -1:
            sock.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"<SerialTransport {self.url} ({state})>"


def list_serial_ports() -> list[tuple[str, str, str]]:
    """The serial ports the operating system lists, as pyserial's ``list_ports`` finds them.

    Returns
    -------
    list of (device, description, hwid)
        E.g. ``("/dev/ttyUSB0", "FT232R USB UART", "USB VID:PID=0403:6001 ...")``;
        ``hwid`` is ``"n/a"`` for a port with no hardware behind it that pyserial knows.
    """
    from serial.tools import list_ports

    return [(str(p.device), str(p.description or ""), str(p.hwid or "n/a")) for p in list_ports.comports()]
