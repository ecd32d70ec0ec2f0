"""Device URLs: each form opens the right transport; each bad one gets one clear error."""

from __future__ import annotations

import os
import socket

import pytest

from mpitof.driver.transports.serial_port import SerialTransport
from mpitof.driver.urls import SCHEMES, open_transport, parse_usb_id
from mpitof.emulator.serve import PtyServer, TcpServer
from mpitof.errors import (
    ConfigError,
    DeviceError,
    DeviceNotFound,
    DevicePermissionError,
)

MISSING_TTY = "/dev/ttyMPITOF-no-such-port"


def _libusb_available() -> bool:
    import usb.backend.libusb1

    return usb.backend.libusb1.get_backend() is not None


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


# -- good URLs ---------------------------------------------------------------------------


@pytest.mark.parametrize("form", ["plain", "serial", "serial-options"])
def test_serial_forms_open_a_port(loopback, form):
    with PtyServer(loopback) as server:
        url = {
            "plain": server.path,
            "serial": f"serial://{server.path}",
            "serial-options": f"serial://{server.path}?baudrate=115200&rtscts=0&xonxoff=off",
        }[form]
        with open_transport(url) as transport:
            assert isinstance(transport, SerialTransport)
            assert transport.url == url
            transport.write(b"ping")
            assert transport.read_exact(4, 2.0) == b"ping"


def test_socket_url_goes_through_pyserial(loopback):
    with TcpServer(loopback) as server, open_transport(server.url) as transport:
        transport.write(b"ping")
        assert transport.read_exact(4, 2.0) == b"ping"


def test_usb_id_parsing():
    assert parse_usb_id("usb://1209:0001", "1209:0001") == (0x1209, 0x0001)
    assert parse_usb_id("usb://ABCD:ef", "ABCD:ef") == (0xABCD, 0xEF)
    assert parse_usb_id("usb://", "") == (0x1209, 0x0001)


# -- bad URLs ----------------------------------------------------------------------------


@pytest.mark.parametrize("url", ["ftp://paper", "http://127.0.0.1:80", "emulator+bluetooth://paper"])
def test_unknown_scheme_lists_the_valid_ones(url):
    with pytest.raises(DeviceNotFound) as raised:
        open_transport(url)
    message = str(raised.value)
    assert "\n" not in message
    assert "unknown URL scheme" in message
    for scheme in SCHEMES:
        assert f"{scheme}://" in message


@pytest.mark.parametrize("url", ["", "   ", "ttyUSB0", "COM3"])
def test_not_a_url(url):
    with pytest.raises(DeviceNotFound, match="serial://"):
        open_transport(url)


@pytest.mark.parametrize("url", [MISSING_TTY, f"serial://{MISSING_TTY}?baudrate=3000000"])
def test_missing_port_names_the_path(url):
    with pytest.raises(DeviceNotFound, match=MISSING_TTY):
        open_transport(url)


def test_nothing_listening_at_a_socket():
    url = f"socket://127.0.0.1:{_free_port()}"
    with pytest.raises(DeviceNotFound, match="127.0.0.1"):
        open_transport(url)


@pytest.mark.parametrize(
    "query, match",
    [
        ("parity=E", "unknown serial option 'parity'"),
        ("baudrate=fast", "baudrate"),
        ("baudrate=-9600", "positive"),
        ("baudrate=9600&baudrate=115200", "given twice"),
        ("rtscts=maybe", "rtscts"),
    ],
)
def test_bad_serial_options(query, match):
    with pytest.raises(ConfigError, match=match):
        open_transport(f"serial://{MISSING_TTY}?{query}")


def test_serial_url_without_port():
    with pytest.raises(ConfigError, match="no port"):
        open_transport("serial://")


@pytest.mark.parametrize("url", ["usb://1209", "usb://xyz:0001", "usb://12345:0001", "usb://1209:0001:7"])
def test_malformed_usb_id(url):
    with pytest.raises(ConfigError, match="VID:PID"):
        open_transport(url)


def test_unknown_usb_option():
    with pytest.raises(ConfigError, match="valid: serial"):
        open_transport("usb://1209:0001?speed=high")


@pytest.mark.skipif(_libusb_available(), reason="libusb is installed here")
def test_usb_without_libusb_says_so():
    with pytest.raises(DeviceError, match="libusb-1.0 was not found") as raised:
        open_transport("usb://1209:0001")
    assert type(raised.value) is DeviceError


@pytest.mark.skipif(not _libusb_available(), reason="libusb is not installed here")
def test_usb_device_not_plugged_in():
    with pytest.raises(DeviceNotFound, match="1209:fffe"):
        open_transport("usb://1209:fffe")


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to make a port the test user cannot open")
def test_permission_denied_mentions_the_udev_rule(loopback):
    """A real EACCES: a child process drops to 'nobody' and opens a root-only pty."""
    with PtyServer(loopback) as server:
        os.chmod(server.path, 0o600)
        read_end, write_end = os.pipe()
        pid = os.fork()
        if pid == 0:  # child: no pytest machinery from here on
            try:
                os.setgid(65534)
                os.setuid(65534)
                try:
                    open_transport(server.path)
                    report = "opened"
                except Exception as exc:  # noqa: BLE001 - reported to the parent
                    report = f"{type(exc).__name__}: {exc}"
                os.write(write_end, report.encode())
            finally:
                os._exit(0)
        os.close(write_end)
        report = os.read(read_end, 4096).decode()
        os.close(read_end)
        os.waitpid(pid, 0)
    assert report.startswith(DevicePermissionError.__name__), report
    assert "99-mpitof.rules" in report
