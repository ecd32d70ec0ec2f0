"""pyusb's real core code runs against the emulator's USB backend."""

from __future__ import annotations

import errno

import pytest
import usb.core
import usb.util

from mpitof.emulator.usb_backend import (
    ENDPOINT_IN,
    ENDPOINT_OUT,
    LIBUSB_ERROR_NO_DEVICE,
    MAX_PACKET_SIZE,
    PRODUCT_ID,
    VENDOR_ID,
    EmulatedUsbBackend,
)


class FakeClock:
    """Monotonic time that moves only when told (or when a transfer 'sleeps')."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def backend(loopback, clock) -> EmulatedUsbBackend:
    return EmulatedUsbBackend(loopback, serial_number="SN-42", clock=clock, sleep=clock.advance)


def _find(backend):
    return usb.core.find(backend=backend, idVendor=VENDOR_ID, idProduct=PRODUCT_ID)


def test_found_by_vid_pid_with_complete_descriptors(backend):
    device = _find(backend)
    assert device is not None
    assert (device.idVendor, device.idProduct) == (0x1209, 0x0001)
    assert device.bus == 1 and device.address >= 1
    assert device.port_number == 1 and device.port_numbers == (1,)
    assert device.speed == 3  # high speed
    # pyusb's own dump walks every descriptor and every string.
    text = str(device)
    assert "ENDPOINT 0x1: Bulk OUT" in text and "ENDPOINT 0x81: Bulk IN" in text
    assert "Vendor Specific" in text
    assert device.serial_number == "SN-42"
    assert device.manufacturer == "mpitof"
    assert "emulated" in device.product


def test_other_ids_are_not_found(backend):
    assert usb.core.find(backend=backend, idVendor=0x1209, idProduct=0x0002) is None
    assert len(list(usb.core.find(find_all=True, backend=backend))) == 1


def test_configuration_interface_and_bulk_endpoints(backend):
    device = _find(backend)
    device.set_configuration()
    config = device.get_active_configuration()
    assert config.bConfigurationValue == 1
    interfaces = list(config)
    assert len(interfaces) == 1
    endpoints = interfaces[0].endpoints()
    assert [e.bEndpointAddress for e in endpoints] == [ENDPOINT_OUT, ENDPOINT_IN]
    for endpoint in endpoints:
        assert usb.util.endpoint_type(endpoint.bmAttributes) == usb.util.ENDPOINT_TYPE_BULK
        assert endpoint.wMaxPacketSize == MAX_PACKET_SIZE
        assert list(endpoint.extra_descriptors) == []


def test_bulk_transfers_reach_the_link(backend, loopback):
    device = _find(backend)
    device.set_configuration()
    assert device.write(ENDPOINT_OUT, b"hello board", timeout=100) == 11
    assert loopback.received == 11
    assert bytes(device.read(ENDPOINT_IN, 512, timeout=100)) == b"hello board"


def test_bulk_read_honours_the_buffer_size(backend):
    device = _find(backend)
    device.set_configuration()
    device.write(ENDPOINT_OUT, bytes(range(200)), timeout=100)
    assert bytes(device.read(ENDPOINT_IN, 64, timeout=100)) == bytes(range(64))
    assert bytes(device.read(ENDPOINT_IN, 512, timeout=100)) == bytes(range(64, 200))


def test_bulk_read_with_nothing_queued_times_out_after_its_timeout(backend, clock):
    device = _find(backend)
    device.set_configuration()
    start = clock.now
    with pytest.raises(usb.core.USBTimeoutError) as raised:
        device.read(ENDPOINT_IN, 512, timeout=250)
    assert raised.value.errno == errno.ETIMEDOUT
    assert clock.now - start == pytest.approx(0.25, abs=0.01)


def test_transfers_need_a_configuration(backend):
    device = _find(backend)
    with pytest.raises(usb.core.USBError, match="Configuration not set"):
        device.write(ENDPOINT_OUT, b"x", timeout=10)


def test_disconnect_hides_the_device_then_it_comes_back(backend, loopback, clock):
    assert loopback.on_disconnect == backend.disconnect  # the fault wrapper's hook
    device = _find(backend)
    device.set_configuration()
    old_address = device.address
    loopback.on_disconnect(0.5)
    assert _find(backend) is None
    with pytest.raises(usb.core.USBError) as raised:
        device.write(ENDPOINT_OUT, b"x", timeout=10)
    assert raised.value.backend_error_code == LIBUSB_ERROR_NO_DEVICE
    assert raised.value.errno == errno.ENODEV
    clock.advance(0.5)
    again = _find(backend)
    assert again is not None and again.address != old_address
    # The old Device object stays spent; the new one works.
    with pytest.raises(usb.core.USBError):
        device.write(ENDPOINT_OUT, b"x", timeout=10)
    again.set_configuration()
    again.write(ENDPOINT_OUT, b"back", timeout=10)
    assert bytes(again.read(ENDPOINT_IN, 512, timeout=10)) == b"back"
    usb.util.dispose_resources(device)  # releasing a vanished device does not raise
    assert backend.disconnects == 1


def test_reset_resets_the_board_and_reenumerates(backend, loopback):
    device = _find(backend)
    device.set_configuration()
    device.reset()
    assert loopback.resets == 1
    with pytest.raises(usb.core.USBError):
        device.write(ENDPOINT_OUT, b"x", timeout=10)
    assert _find(backend) is not None


def test_unsupported_control_request_stalls(backend):
    device = _find(backend)
    with pytest.raises(usb.core.USBError, match="Pipe error"):
        device.ctrl_transfer(0x40, 0x01, 0, 0, b"")


def test_negative_disconnect_duration_is_refused(backend):
    with pytest.raises(ValueError, match=">= 0"):
        backend.disconnect(-1.0)
