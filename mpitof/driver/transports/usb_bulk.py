"""USB transport: the board's two bulk endpoints through pyusb.

The backend is injectable, as pyusb's ``usb.core.find(backend=...)`` intends: on
the lab machine it is libusb, found as usual; for tests it is the emulator's
:class:`mpitof.emulator.usb_backend.EmulatedUsbBackend`, so that pyusb's real core
code runs in both cases.

Bulk IN transfers deliver packets; an internal buffer turns them into the byte
stream that :class:`~mpitof.driver.transports.base.Transport` promises.  A pyusb
``Device`` is not thread-safe, so every use of it holds one lock.  After a
disconnect or a reset the old ``Device`` is spent: :meth:`UsbTransport.reconnect`
calls ``usb.core.find()`` again, with the same backend object.
"""

from __future__ import annotations

import errno
import math
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import usb.core
import usb.util

from mpitof.driver.transports.base import Transport, retry_while_missing
from mpitof.errors import (
    DeviceError,
    DeviceNotFound,
    DevicePermissionError,
    TransportError,
    TransportTimeout,
)

#: The pyusb backend type (``usb.backend.IBackend`` or anything that behaves so).
Backend = Any

#: Smallest and largest size of one bulk IN request, bytes.
_MIN_READ = 16 * 1024
_MAX_READ = 1024 * 1024
#: Timeout of a single write or read transfer when the caller gives none, seconds.
DEFAULT_WRITE_TIMEOUT_S = 5.0
#: How long :meth:`UsbTransport.reconnect` waits for re-enumeration, seconds; by
#: default one attempt (the camera has its own retry and back-off policy).
DEFAULT_RECONNECT_TIMEOUT_S = 0.0
#: Timeout of the transfers that drain the device in :meth:`UsbTransport.discard_input`, ms.
_DRAIN_TIMEOUT_MS = 2
_DRAIN_MAX_TRANSFERS = 256

_UDEV_HINT = (
    "install the udev rule configs/99-mpitof.rules (see the README) and add yourself "
    "to the 'plugdev' group"
)
_LIBUSB_HINT = (
    "libusb-1.0 was not found: install it (Debian/Ubuntu: 'apt install libusb-1.0-0', "
    "macOS: 'brew install libusb')"
)


def _ms(seconds: float) -> int:
    """pyusb timeout in ms; never 0, which libusb takes as 'wait for ever'."""
    return max(1, math.ceil(seconds * 1000.0))


def _is_permission(exc: BaseException) -> bool:
    return getattr(exc, "errno", None) in (errno.EACCES, errno.EPERM) or getattr(
        exc, "backend_error_code", None
    ) == -3  # LIBUSB_ERROR_ACCESS


class UsbTransport(Transport):
    """A byte stream over the board's bulk OUT and bulk IN endpoints.

    Parameters
    ----------
    vid, pid : int
        USB vendor and product ID, 0..0xFFFF (the board is 0x1209:0x0001).
    serial_number : str, optional
        Pick the device with this iSerialNumber string when several are plugged in.
    backend : usb.backend.IBackend, optional
        The pyusb backend; by default pyusb picks libusb as usual.
    url : str, optional
        The mpitof URL this transport was opened from (for messages).
    write_timeout_s : float
        Timeout of one bulk OUT write.
    reconnect_timeout_s : float
        How long :meth:`reconnect` waits for the device to enumerate again.
    on_close : iterable of callables
        Called once, in order, after the device is released.

    Raises
    ------
    DeviceNotFound
        If no device with that VID:PID (and serial number) is plugged in.
    DevicePermissionError
        If the device is there but the operating system refuses access.
    DeviceError
        If pyusb finds no backend (libusb missing).
    TransportError
        If configuring the device or claiming its interface fails.
    """

    def __init__(
        self,
        vid: int,
        pid: int,
        *,
        serial_number: str | None = None,
        backend: Backend | None = None,
        url: str | None = None,
        write_timeout_s: float = DEFAULT_WRITE_TIMEOUT_S,
        reconnect_timeout_s: float = DEFAULT_RECONNECT_TIMEOUT_S,
        on_close: Iterable[Callable[[], None]] = (),
    ):
        for name, value in (("vid", vid), ("pid", pid)):
            if not 0 <= value <= 0xFFFF:
                raise ValueError(f"{name} must be in 0..0xFFFF, got {value:#x}")
        if write_timeout_s <= 0 or reconnect_timeout_s < 0:
            raise ValueError("write_timeout_s must be > 0 and reconnect_timeout_s >= 0")
        self.vid = vid
        self.pid = pid
        self.serial_number = serial_number
        self.url = url or f"usb://{vid:04x}:{pid:04x}" + (
            f"?serial={serial_number}" if serial_number else ""
        )
        self._backend = backend
        self._write_timeout_s = write_timeout_s
        self._reconnect_timeout_s = reconnect_timeout_s
        self._on_close = list(on_close)
        self._lock = threading.RLock()
        self._rx = bytearray()
        self._closed = False
        self._device: usb.core.Device | None = None
        try:
            self._connect()
        except BaseException:
            self._run_on_close()
            raise

    # -- finding and claiming --------------------------------------------------------

    @property
    def device(self) -> usb.core.Device | None:
        """The pyusb ``Device`` in use (``None`` while disconnected)."""
        return self._device

    def _find(self) -> usb.core.Device:
        try:
            candidates = list(
                usb.core.find(
                    find_all=True, backend=self._backend, idVendor=self.vid, idProduct=self.pid
                )
            )
        except usb.core.NoBackendError as exc:
            raise DeviceError(f"{self.url}: {_LIBUSB_HINT}") from exc
        except usb.core.USBError as exc:
            raise TransportError(
                f"{self.url}: USB enumeration failed: {exc}",
                backend_error_code=exc.backend_error_code,
            ) from exc
        denied = False
        for device in candidates:
            if self.serial_number is None:
                return device
            try:
                if device.serial_number == self.serial_number:
                    return device
            except (usb.core.USBError, ValueError) as exc:
                denied = denied or _is_permission(exc) or isinstance(exc, ValueError)
        wanted = f"{self.vid:04x}:{self.pid:04x}"
        if self.serial_number is not None:
            wanted += f" with serial number {self.serial_number!r}"
            if denied:
                raise DevicePermissionError(
                    f"{self.url}: cannot read the serial number of {self.vid:04x}:"
                    f"{self.pid:04x}: {_UDEV_HINT}"
                )
        raise DeviceNotFound(
            f"no USB device {wanted} is plugged in ({len(candidates)} with that VID:PID); "
            "check the cable and 'lsusb'"
        )

    def _connect(self) -> None:
        device = self._find()
        if self._backend is None:
            self._backend = device.backend  # reconnect() must use the same backend
        try:
            try:
                config = device.get_active_configuration()
            except usb.core.USBError as exc:
                if _is_permission(exc):
                    raise
                config = None
            if config is None or config.bConfigurationValue != 1:
                device.set_configuration(1)
                config = device.get_active_configuration()
            interface = config[(0, 0)]
            self._ep_out = self._endpoint(interface, usb.util.ENDPOINT_OUT)
            self._ep_in = self._endpoint(interface, usb.util.ENDPOINT_IN)
            usb.util.claim_interface(device, interface.bInterfaceNumber)
        except usb.core.USBError as exc:
            usb.util.dispose_resources(device)
            if _is_permission(exc):
                raise DevicePermissionError(f"{self.url}: permission denied: {_UDEV_HINT}") from exc
            if exc.errno == errno.EBUSY:
                raise TransportError(
                    f"{self.url}: the interface is claimed by another program",
                    backend_error_code=exc.backend_error_code,
                ) from exc
            raise TransportError(
                f"{self.url}: cannot configure the device: {exc}",
                backend_error_code=exc.backend_error_code,
            ) from exc
        self._interface = interface.bInterfaceNumber
        self._packet_size = self._ep_in.wMaxPacketSize or 512
        self._device = device

    def _endpoint(self, interface: usb.core.Interface, direction: int) -> usb.core.Endpoint:
        endpoint = usb.util.find_descriptor(
            interface,
            custom_match=lambda e: usb.util.endpoint_direction(e.bEndpointAddress) == direction
            and usb.util.endpoint_type(e.bmAttributes) == usb.util.ENDPOINT_TYPE_BULK,
        )
        if endpoint is None:
            which = "IN" if direction == usb.util.ENDPOINT_IN else "OUT"
            raise DeviceNotFound(f"{self.url}: the device has no bulk {which} endpoint")
        return endpoint

    def _release(self) -> None:
        device, self._device = self._device, None
        if device is None:
            return
        try:
            usb.util.release_interface(device, self._interface)
        except usb.core.USBError:
            pass  # an unplugged device cannot release anything
        try:
            usb.util.dispose_resources(device)
        except usb.core.USBError:
            pass

    def _active_device(self) -> usb.core.Device:
        if self._closed:
            raise TransportError(f"{self.url}: the transport is closed")
        if self._device is None:
            raise TransportError(f"{self.url}: the device is disconnected; reconnect() first")
        return self._device

    def _link_error(self, action: str, exc: usb.core.USBError) -> TransportError:
        return TransportError(
            f"{self.url}: {action} failed: {exc}", backend_error_code=exc.backend_error_code
        )

    # -- Transport -------------------------------------------------------------------

    def write(self, data: bytes) -> None:
        """Send all of ``data`` through the bulk OUT endpoint.

        Raises
        ------
        TransportTimeout
            If the device did not take the data within ``write_timeout_s``.
        TransportError
            If the transfer failed (``backend_error_code`` holds libusb's code;
            -4 means the device is gone).
        """
        with self._lock:
            device = self._active_device()
            view = memoryview(data)
            deadline = time.monotonic() + self._write_timeout_s
            while view:
                try:
                    written = device.write(
                        self._ep_out, bytes(view), timeout=_ms(deadline - time.monotonic())
                    )
                except usb.core.USBTimeoutError as exc:
                    raise TransportTimeout(
                        f"{self.url}: write of {len(data)} bytes timed out",
                        backend_error_code=exc.backend_error_code,
                    ) from exc
                except usb.core.USBError as exc:
                    raise self._link_error("bulk write", exc) from exc
                view = view[written:]

    def read_exact(self, n: int, timeout_s: float) -> bytes:
        """Return exactly ``n`` bytes from the bulk IN stream.

        Raises
        ------
        ValueError
            If ``n`` or ``timeout_s`` is negative.
        TransportTimeout
            If fewer than ``n`` bytes arrived within ``timeout_s``; those are dropped.
        TransportError
            If a transfer failed (``backend_error_code`` holds libusb's code).
        """
        if n < 0 or timeout_s < 0:
            raise ValueError(f"n and timeout_s must be >= 0, got n={n}, timeout_s={timeout_s}")
        with self._lock:
            device = self._active_device()
            return self._read_exact(device, n, timeout_s)

    def _read_exact(self, device: usb.core.Device, n: int, timeout_s: float) -> bytes:
        deadline = time.monotonic() + timeout_s
        while len(self._rx) < n:
            remaining = deadline - time.monotonic()
            if remaining <= 0 and timeout_s > 0:
                break
            need = n - len(self._rx)
            size = min(max(-(-need // self._packet_size) * self._packet_size, _MIN_READ), _MAX_READ)
            try:
                self._rx += device.read(self._ep_in, size, timeout=_ms(remaining))
            except usb.core.USBTimeoutError:
                pass
            except usb.core.USBError as exc:
                self._rx.clear()
                raise self._link_error("bulk read", exc) from exc
            if timeout_s == 0:
                break
        if len(self._rx) < n:
            got = len(self._rx)
            self._rx.clear()
            raise TransportTimeout(f"{self.url}: {got} of {n} bytes arrived within {timeout_s:g} s")
        data = bytes(self._rx[:n])
        del self._rx[:n]
        return data

    def discard_input(self) -> int:
        """Drop the buffered bytes and whatever the device has queued; return how many."""
        with self._lock:
            device = self._active_device()
            dropped = len(self._rx)
            self._rx.clear()
            for _ in range(_DRAIN_MAX_TRANSFERS):
                try:
                    chunk = device.read(self._ep_in, _MIN_READ, timeout=_DRAIN_TIMEOUT_MS)
                except usb.core.USBTimeoutError:
                    break
                except usb.core.USBError as exc:
                    raise self._link_error("bulk read", exc) from exc
                if not chunk:
                    break
                dropped += len(chunk)
            return dropped

    def reconnect(self) -> None:
        """Release the old device, then find and claim it again (same backend).

        Waits up to ``reconnect_timeout_s`` for the device to enumerate again.

        Raises
        ------
        DeviceNotFound
            If it is still absent when the time is up.
        DevicePermissionError, TransportError
            If it reappeared but cannot be claimed.
        """
        with self._lock:
            if self._closed:
                raise TransportError(f"{self.url}: the transport is closed")
            self._release()
            self._rx.clear()
            retry_while_missing(self._connect, self._reconnect_timeout_s)

    def close(self) -> None:
        """Release the interface and the device handle.  Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._release()
            finally:
                self._run_on_close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else ("open" if self._device else "disconnected")
        return f"<UsbTransport {self.url} ({state})>"


def list_usb_devices(vid: int, pid: int, *, backend: Backend | None = None) -> list[dict[str, Any]]:
    """The USB devices with this VID:PID, without claiming them.

    Parameters
    ----------
    vid, pid : int
        USB vendor and product ID.
    backend : usb.backend.IBackend, optional
        The pyusb backend; by default pyusb picks libusb as usual.

    Returns
    -------
    list of dict
        One per device: ``bus``, ``address``, ``port_numbers`` (tuple or None),
        ``serial_number`` (None when it cannot be read), ``accessible`` (False when
        opening the device is refused) and ``error`` (why, with the udev hint).

    Raises
    ------
    DeviceError
        If pyusb finds no backend (libusb missing); the message says how to install it.
    TransportError
        If the enumeration itself fails.
    """
    try:
        devices = list(usb.core.find(find_all=True, backend=backend, idVendor=vid, idProduct=pid))
    except usb.core.NoBackendError as exc:
        raise DeviceError(_LIBUSB_HINT) from exc
    except usb.core.USBError as exc:
        raise TransportError(
            f"USB enumeration failed: {exc}", backend_error_code=exc.backend_error_code
        ) from exc
    found: list[dict[str, Any]] = []
    for device in devices:
        entry: dict[str, Any] = {
            "bus": device.bus,
            "address": device.address,
            "port_numbers": tuple(device.port_numbers) if device.port_numbers else None,
            "serial_number": None,
            "accessible": True,
            "error": "",
        }
        try:
            try:
                # Opens a handle (nothing is claimed): a refused open is an access error
                # here, where reading the serial number would only say "no langid".
                device.get_active_configuration()
            except usb.core.USBError as exc:
                if _is_permission(exc):
                    raise
                # else: not configured yet, which is no obstacle to reading strings
            entry["serial_number"] = device.serial_number
        except (usb.core.USBError, ValueError) as exc:
            if _is_permission(exc):
                entry["accessible"] = False
                entry["error"] = f"permission denied: {_UDEV_HINT}"
            else:
                entry["error"] = f"cannot read its serial number: {exc}"
        finally:
            try:
                usb.util.dispose_resources(device)
            except usb.core.USBError:
                pass
        found.append(entry)
    return found
