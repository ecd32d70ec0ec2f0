"""The emulated board as a USB device: a ``usb.backend.IBackend`` for pyusb.

Pass an :class:`EmulatedUsbBackend` to ``usb.core.find(backend=...)`` and pyusb's
real core code (descriptor parsing, configuration, interface claiming, endpoint
look-up, transfers) runs against the emulator, exactly as it does against libusb
and the real board.

The device is VID:PID 1209:0001, high speed, one configuration with one
vendor-specific interface and two bulk endpoints: 0x01 OUT (host to board) and
0x81 IN (board to host), 512-byte packets.  Bulk OUT transfers go to the board's
``write``; bulk IN transfers take what its ``read`` has queued, and when it has
nothing they wait up to the transfer's timeout, then raise the timeout error
pyusb expects from a backend.

Disconnect: a fault-injecting link calls ``link.on_disconnect(duration_s)``
(this backend sets that attribute when the link has it).  From then on the device
is absent from :meth:`~EmulatedUsbBackend.enumerate_devices` for ``duration_s``
seconds and every transfer on a handle opened before fails with a no-device
error, as libusb reports an unplugged device.  Afterwards the device enumerates
again under a new address and must be found and opened anew.
"""

from __future__ import annotations

import array
import errno
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import usb.backend
import usb.core

from mpitof.emulator.serve import BoardLink

#: pid.codes open-source vendor ID and the product ID of the mpitof board.
VENDOR_ID = 0x1209
PRODUCT_ID = 0x0001
#: Endpoint addresses of the bulk pipes.
ENDPOINT_OUT = 0x01
ENDPOINT_IN = 0x81
#: wMaxPacketSize of both bulk endpoints (USB 2.0 high speed).
MAX_PACKET_SIZE = 512
#: ``libusb_speed`` value for high speed (480 Mbit/s).
SPEED_HIGH = 3

MANUFACTURER = "mpitof"
PRODUCT = "mpitof ToF board (emulated)"
DEFAULT_SERIAL_NUMBER = "EMU00001"

# libusb error codes, which pyusb's libusb1 backend puts in ``backend_error_code``.
LIBUSB_ERROR_IO = -1
LIBUSB_ERROR_INVALID_PARAM = -2
LIBUSB_ERROR_NO_DEVICE = -4
LIBUSB_ERROR_BUSY = -6
LIBUSB_ERROR_TIMEOUT = -7
LIBUSB_ERROR_PIPE = -9

_STRING_DESCRIPTOR = 3
_GET_DESCRIPTOR = 0x06
_LANGID_EN_US = 0x0409
#: Longest sleep while a bulk IN transfer waits for the board, seconds.
_POLL_MAX_S = 0.002


def _usb_error(message: str, code: int, errno_value: int | None) -> usb.core.USBError:
    if code == LIBUSB_ERROR_TIMEOUT:
        return usb.core.USBTimeoutError(message, code, errno_value)
    return usb.core.USBError(message, code, errno_value)


# -- descriptors (field names as in the USB specification and pyusb) ------------------


@dataclass
class DeviceDescriptor:
    """Standard device descriptor, plus the topology fields pyusb reads."""

    bLength: int = 18
    bDescriptorType: int = 1
    bcdUSB: int = 0x0200
    bDeviceClass: int = 0x00  # class given per interface
    bDeviceSubClass: int = 0x00
    bDeviceProtocol: int = 0x00
    bMaxPacketSize0: int = 64
    idVendor: int = VENDOR_ID
    idProduct: int = PRODUCT_ID
    bcdDevice: int = 0x0100
    iManufacturer: int = 1
    iProduct: int = 2
    iSerialNumber: int = 3
    bNumConfigurations: int = 1
    bus: int = 1
    address: int = 1
    port_number: int = 1
    port_numbers: tuple[int, ...] = (1,)
    speed: int = SPEED_HIGH


@dataclass
class EndpointDescriptor:
    """Standard endpoint descriptor."""

    bEndpointAddress: int
    bLength: int = 7
    bDescriptorType: int = 5
    bmAttributes: int = 0x02  # bulk
    wMaxPacketSize: int = MAX_PACKET_SIZE
    bInterval: int = 0
    bRefresh: int = 0
    bSynchAddress: int = 0
    extra_descriptors: list[int] = field(default_factory=list)


@dataclass
class InterfaceDescriptor:
    """Standard interface descriptor (vendor-specific class)."""

    bLength: int = 9
    bDescriptorType: int = 4
    bInterfaceNumber: int = 0
    bAlternateSetting: int = 0
    bNumEndpoints: int = 2
    bInterfaceClass: int = 0xFF
    bInterfaceSubClass: int = 0x00
    bInterfaceProtocol: int = 0x00
    iInterface: int = 0
    extra_descriptors: list[int] = field(default_factory=list)


@dataclass
class ConfigurationDescriptor:
    """Standard configuration descriptor."""

    bLength: int = 9
    bDescriptorType: int = 2
    wTotalLength: int = 9 + 9 + 7 + 7
    bNumInterfaces: int = 1
    bConfigurationValue: int = 1
    iConfiguration: int = 0
    bmAttributes: int = 0xC0  # self-powered
    bMaxPower: int = 1  # 2 mA from the bus
    extra_descriptors: list[int] = field(default_factory=list)


_ENDPOINTS = (EndpointDescriptor(ENDPOINT_OUT), EndpointDescriptor(ENDPOINT_IN))


@dataclass(frozen=True)
class EmulatedDevice:
    """The backend's device identification: one enumeration of the board."""

    generation: int
    address: int


class DeviceHandle:
    """An open handle on one enumeration of the device."""

    def __init__(self, device: EmulatedDevice):
        self.device = device
        self.configuration = 0
        self.claimed: set[int] = set()
        self.closed = False


class EmulatedUsbBackend(usb.backend.IBackend):
    """pyusb backend that presents a board-like object as USB device 1209:0001.

    Parameters
    ----------
    link : board-like
        The emulated board, or a fault wrapper in front of it: ``write(data)``,
        ``read(max_bytes) -> bytes``, ``reset()``.  If it has an ``on_disconnect``
        attribute, the backend sets it to :meth:`disconnect`.
    serial_number : str
        The iSerialNumber string.
    clock : callable, optional
        Monotonic seconds, for disconnect durations and transfer timeouts.
    sleep : callable, optional
        How a waiting bulk IN transfer sleeps.

    Notes
    -----
    Only the methods that pyusb's core calls for a bulk device are implemented;
    the rest keep ``IBackend``'s ``NotImplementedError``.  Not thread-safe, like a
    pyusb ``Device``: one caller at a time (the USB transport holds a lock).
    """

    def __init__(
        self,
        link: BoardLink,
        *,
        serial_number: str = DEFAULT_SERIAL_NUMBER,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ):
        super().__init__()
        self.link = link
        self.serial_number = serial_number
        self._clock = clock
        self._sleep = sleep
        self._lock = threading.RLock()
        self._generation = 1
        self._address = 1
        self._absent_until: float | None = None
        #: How many times the device was unplugged / reset so far.
        self.disconnects = 0
        self.resets = 0
        if hasattr(link, "on_disconnect"):
            link.on_disconnect = self.disconnect

    # -- plugging --------------------------------------------------------------------

    def disconnect(self, duration_s: float) -> None:
        """Unplug the device for ``duration_s`` seconds.

        Handles opened before become invalid for good; the device enumerates again
        (with a new address) once the time is up.
        """
        if duration_s < 0:
            raise ValueError(f"duration_s must be >= 0, got {duration_s}")
        with self._lock:
            self.disconnects += 1
            self._generation += 1
            self._address = self._address % 127 + 1
            self._absent_until = self._clock() + duration_s

    @property
    def present(self) -> bool:
        """True when the device is plugged in (enumerates)."""
        with self._lock:
            if self._absent_until is not None and self._clock() >= self._absent_until:
                self._absent_until = None
            return self._absent_until is None

    def _check_handle(self, handle: DeviceHandle) -> None:
        if handle.closed:
            raise _usb_error("Invalid parameter (handle closed)", LIBUSB_ERROR_INVALID_PARAM,
                             errno.EINVAL)
        if not self.present or handle.device.generation != self._generation:
            raise _usb_error(
                "No such device (it may have been disconnected)",
                LIBUSB_ERROR_NO_DEVICE,
                errno.ENODEV,
            )

    def _check_endpoint(self, handle: DeviceHandle, ep: int, intf: int, address: int) -> None:
        if ep != address:
            raise _usb_error(f"Pipe error (no endpoint {ep:#04x})", LIBUSB_ERROR_PIPE, errno.EPIPE)
        if handle.configuration != 1 or intf not in handle.claimed:
            raise _usb_error(
                "Input/Output Error (interface not claimed)", LIBUSB_ERROR_IO, errno.EIO
            )

    # -- enumeration and descriptors -------------------------------------------------

    def enumerate_devices(self) -> Iterator[EmulatedDevice]:
        """Yield the device while it is plugged in."""
        if self.present:
            with self._lock:
                yield EmulatedDevice(self._generation, self._address)

    def get_parent(self, dev: EmulatedDevice) -> None:
        """The emulated device hangs off no hub that pyusb can see."""
        return None

    def get_device_descriptor(self, dev: EmulatedDevice) -> DeviceDescriptor:
        return DeviceDescriptor(address=dev.address)

    def get_configuration_descriptor(self, dev: EmulatedDevice, config: int):
        if config != 0:
            raise IndexError(f"Invalid configuration index {config}")
        return ConfigurationDescriptor()

    def get_interface_descriptor(self, dev: EmulatedDevice, intf: int, alt: int, config: int):
        self.get_configuration_descriptor(dev, config)
        if intf != 0:
            raise IndexError(f"Invalid interface index {intf}")
        if alt != 0:
            raise IndexError(f"Invalid alternate setting index {alt}")
        return InterfaceDescriptor()

    def get_endpoint_descriptor(self, dev: EmulatedDevice, ep: int, intf: int, alt: int,
                                config: int):
        self.get_interface_descriptor(dev, intf, alt, config)
        if not 0 <= ep < len(_ENDPOINTS):
            raise IndexError(f"Invalid endpoint index {ep}")
        return _ENDPOINTS[ep]

    # -- handles, configuration, interfaces ------------------------------------------

    def open_device(self, dev: EmulatedDevice) -> DeviceHandle:
        with self._lock:
            if not self.present or dev.generation != self._generation:
                raise _usb_error("No such device (it may have been disconnected)",
                                 LIBUSB_ERROR_NO_DEVICE, errno.ENODEV)
            return DeviceHandle(dev)

    def close_device(self, dev_handle: DeviceHandle) -> None:
        dev_handle.closed = True
        dev_handle.claimed.clear()

    def set_configuration(self, dev_handle: DeviceHandle, config_value: int) -> None:
        self._check_handle(dev_handle)
        if config_value not in (0, 1):
            raise _usb_error(f"Not found (configuration {config_value})", -5, errno.ENOENT)
        if dev_handle.claimed:
            raise _usb_error("Resource busy (interface claimed)", LIBUSB_ERROR_BUSY, errno.EBUSY)
        dev_handle.configuration = config_value

    def get_configuration(self, dev_handle: DeviceHandle) -> int:
        self._check_handle(dev_handle)
        return dev_handle.configuration

    def set_interface_altsetting(self, dev_handle: DeviceHandle, intf: int, altsetting: int):
        self._check_handle(dev_handle)
        if intf != 0 or altsetting != 0:
            raise _usb_error("Not found (alternate setting)", -5, errno.ENOENT)

    def claim_interface(self, dev_handle: DeviceHandle, intf: int) -> None:
        self._check_handle(dev_handle)
        if intf != 0:
            raise _usb_error(f"Not found (interface {intf})", -5, errno.ENOENT)
        dev_handle.claimed.add(intf)

    def release_interface(self, dev_handle: DeviceHandle, intf: int) -> None:
        self._check_handle(dev_handle)
        dev_handle.claimed.discard(intf)

    # -- transfers -------------------------------------------------------------------

    def bulk_write(self, dev_handle: DeviceHandle, ep: int, intf: int, data: array.array,
                   timeout: int) -> int:
        """Hand the bytes of a bulk OUT transfer to the board; return how many."""
        with self._lock:
            self._check_handle(dev_handle)
            self._check_endpoint(dev_handle, ep, intf, ENDPOINT_OUT)
            payload = data.tobytes()
            self.link.write(payload)
            return len(payload)

    def bulk_read(self, dev_handle: DeviceHandle, ep: int, intf: int, buff: array.array,
                  timeout: int) -> int:
        """Fill ``buff`` with what the board has queued; wait up to ``timeout`` ms.

        ``timeout`` 0 waits for ever, as in libusb.

        Raises
        ------
        usb.core.USBTimeoutError
            If the board had nothing to send before the timeout.
        usb.core.USBError
            No-device error after a disconnect, pipe error for a wrong endpoint.
        """
        size = len(buff) * buff.itemsize
        deadline = None if timeout == 0 else self._clock() + timeout / 1000.0
        pause = _POLL_MAX_S / 16
        while True:
            with self._lock:
                self._check_handle(dev_handle)
                self._check_endpoint(dev_handle, ep, intf, ENDPOINT_IN)
                data = self.link.read(size)
            if data:
                memoryview(buff).cast("B")[: len(data)] = data
                return len(data)
            if deadline is not None and self._clock() >= deadline:
                raise _usb_error("Operation timed out", LIBUSB_ERROR_TIMEOUT, errno.ETIMEDOUT)
            self._sleep(pause)
            pause = min(2 * pause, _POLL_MAX_S)

    def ctrl_transfer(self, dev_handle: DeviceHandle, bmRequestType: int, bRequest: int,
                      wValue: int, wIndex: int, data: array.array, timeout: int) -> int:
        """Answer GET_DESCRIPTOR for string descriptors; stall anything else."""
        self._check_handle(dev_handle)
        if bmRequestType == 0x80 and bRequest == _GET_DESCRIPTOR \
                and wValue >> 8 == _STRING_DESCRIPTOR:
            reply = self._string_descriptor(wValue & 0xFF, wIndex)
            if reply is not None:
                size = min(len(reply), len(data) * data.itemsize)
                memoryview(data).cast("B")[:size] = reply[:size]
                return size
        raise _usb_error("Pipe error (request not supported)", LIBUSB_ERROR_PIPE, errno.EPIPE)

    def _string_descriptor(self, index: int, langid: int) -> bytes | None:
        if index == 0:
            return bytes([4, _STRING_DESCRIPTOR]) + _LANGID_EN_US.to_bytes(2, "little")
        strings = {1: MANUFACTURER, 2: PRODUCT, 3: self.serial_number}
        if index not in strings or langid != _LANGID_EN_US:
            return None
        encoded = strings[index].encode("utf-16-le")
        return bytes([2 + len(encoded), _STRING_DESCRIPTOR]) + encoded

    def clear_halt(self, dev_handle: DeviceHandle, ep: int) -> None:
        self._check_handle(dev_handle)
        if ep not in (ENDPOINT_OUT, ENDPOINT_IN):
            raise _usb_error(f"Pipe error (no endpoint {ep:#04x})", LIBUSB_ERROR_PIPE, errno.EPIPE)

    def reset_device(self, dev_handle: DeviceHandle) -> None:
        """Port reset: the board restarts and re-enumerates; the handle is spent."""
        self._check_handle(dev_handle)
        with self._lock:
            self.resets += 1
            self.link.reset()
            self._generation += 1
            self._address = self._address % 127 + 1

    def is_kernel_driver_active(self, dev_handle: DeviceHandle, intf: int) -> bool:
        """No kernel driver binds to a vendor-specific interface."""
        self._check_handle(dev_handle)
        return False
