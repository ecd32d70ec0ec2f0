"""Serial and USB transports over real paths (pty, TCP socket://, pyusb backend).

A loopback link stands where the board would be, so these tests check the byte
stream itself: exact reads, short reads never passed on, discarding, reconnecting,
closing.
"""

from __future__ import annotations

import os
import time

import pytest

from mpitof.driver.transports.serial_port import SerialTransport
from mpitof.driver.transports.usb_bulk import UsbTransport
from mpitof.emulator.serve import PtyServer, TcpServer
from mpitof.emulator.usb_backend import LIBUSB_ERROR_NO_DEVICE, EmulatedUsbBackend
from mpitof.errors import DeviceNotFound, TransportError, TransportTimeout


def _pty(link):
    server = PtyServer(link)
    return SerialTransport(server.path, on_close=[server.close])


def _tcp(link):
    server = TcpServer(link)
    return SerialTransport(server.url, on_close=[server.close])


def _usb(link):
    return UsbTransport(0x1209, 0x0001, backend=EmulatedUsbBackend(link), reconnect_timeout_s=2.0)


# TCP is the pty's SerialTransport over pyserial's socket://, whose close sleeps 0.3 s:
# slow here, and kept in the fast subset by test_contract.py and test_serve.py.
@pytest.fixture(params=[_pty, pytest.param(_tcp, marks=pytest.mark.slow), _usb], ids=["pty", "tcp", "usb"])
def transport(request, loopback):
    opened = request.param(loopback)
    yield opened
    opened.close()


def test_read_exact_returns_exactly_what_was_asked(transport):
    transport.write(b"0123456789")
    assert transport.read_exact(4, 2.0) == b"0123"
    assert transport.read_exact(6, 2.0) == b"456789"
    assert transport.read_exact(0, 0.0) == b""


def test_large_payload_arrives_intact(transport):
    payload = os.urandom(600_000)  # about four frames
    transport.write(payload)
    assert transport.read_exact(len(payload), 10.0) == payload


def test_short_read_is_a_timeout_never_data(transport):
    transport.write(b"12345")
    start = time.monotonic()
    with pytest.raises(TransportTimeout, match="5 of 10 bytes"):
        transport.read_exact(10, 0.2)
    assert time.monotonic() - start >= 0.2
    # The five bytes that did arrive were dropped, not kept for the next read.
    with pytest.raises(TransportTimeout, match="0 of 1 bytes"):
        transport.read_exact(1, 0.05)
    transport.write(b"next")
    assert transport.read_exact(4, 2.0) == b"next"


def test_discard_input_drops_and_counts(transport):
    transport.write(b"garbage!")
    time.sleep(0.05)
    assert transport.discard_input() == 8
    assert transport.discard_input() == 0
    transport.write(b"ok")
    assert transport.read_exact(2, 2.0) == b"ok"


def test_reconnect_gives_a_working_stream(transport):
    transport.write(b"before")
    assert transport.read_exact(6, 2.0) == b"before"
    transport.reconnect()
    transport.write(b"after")
    assert transport.read_exact(5, 2.0) == b"after"


def test_close_is_idempotent_and_final(transport):
    transport.close()
    transport.close()
    with pytest.raises(TransportError, match="closed"):
        transport.write(b"x")
    with pytest.raises(TransportError, match="closed"):
        transport.read_exact(1, 0.1)


def test_bad_arguments_are_refused(transport):
    with pytest.raises(ValueError):
        transport.read_exact(-1, 1.0)
    with pytest.raises(ValueError):
        transport.read_exact(1, -1.0)


def test_close_runs_owned_cleanups_once(loopback):
    server = PtyServer(loopback)
    calls = []
    transport = SerialTransport(server.path, on_close=[server.close, lambda: calls.append(1)])
    transport.close()
    transport.close()
    assert calls == [1]
    assert not server.running


@pytest.mark.parametrize("make_server", [PtyServer, pytest.param(TcpServer, marks=pytest.mark.slow)], ids=["pty", "tcp"])
def test_serial_link_loss_is_a_transport_error(loopback, make_server):
    server = make_server(loopback)
    port = server.path if isinstance(server, PtyServer) else server.url
    transport = SerialTransport(port, reconnect_timeout_s=0.2)
    try:
        server.close()
        with pytest.raises(TransportError) as raised:
            transport.write(b"x" * 4096)
            transport.read_exact(1, 1.0)
        assert not isinstance(raised.value, TransportTimeout)
        with pytest.raises(DeviceNotFound):
            transport.reconnect()  # nothing there any more
    finally:
        transport.close()


def test_usb_unplug_then_reconnect(loopback):
    backend = EmulatedUsbBackend(loopback)
    transport = UsbTransport(0x1209, 0x0001, backend=backend, reconnect_timeout_s=2.0)
    try:
        backend.disconnect(0.2)
        with pytest.raises(TransportError) as raised:
            transport.write(b"x")
        assert raised.value.backend_error_code == LIBUSB_ERROR_NO_DEVICE
        start = time.monotonic()
        transport.reconnect()  # waits for re-enumeration
        assert time.monotonic() - start >= 0.15
        transport.write(b"again")
        assert transport.read_exact(5, 2.0) == b"again"
    finally:
        transport.close()


def test_usb_reconnect_gives_up_when_the_device_stays_away(loopback):
    backend = EmulatedUsbBackend(loopback)
    transport = UsbTransport(0x1209, 0x0001, backend=backend, reconnect_timeout_s=0.1)
    try:
        backend.disconnect(60.0)
        with pytest.raises(DeviceNotFound, match="1209:0001"):
            transport.reconnect()
        with pytest.raises(TransportError, match="disconnected"):
            transport.write(b"x")
    finally:
        transport.close()


def test_usb_picks_the_device_by_serial_number(loopback):
    backend = EmulatedUsbBackend(loopback, serial_number="BOARD-7")
    with UsbTransport(0x1209, 0x0001, serial_number="BOARD-7", backend=backend) as transport:
        transport.write(b"hi")
        assert transport.read_exact(2, 1.0) == b"hi"
    with pytest.raises(DeviceNotFound, match="BOARD-8"):
        UsbTransport(0x1209, 0x0001, serial_number="BOARD-8", backend=backend)


def test_usb_rejects_ids_out_of_range(loopback):
    with pytest.raises(ValueError, match="0..0xFFFF"):
        UsbTransport(0x12345, 1, backend=EmulatedUsbBackend(loopback))
