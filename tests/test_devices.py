"""``mpitof devices``: USB boards through pyusb's real core code on the emulator's
backend (one accessible, one whose open is refused), serial ports probed with
IDENTIFY on real pseudo-terminals (one served by the emulator, one silent)."""

from __future__ import annotations

import errno
import io
import json
import os
from contextlib import redirect_stderr, redirect_stdout

import pytest
import usb.core

from mpitof.cli.devices import format_table
from mpitof.cli.main import main
from mpitof.driver.discovery import discover
from mpitof.emulator import make_board
from mpitof.emulator.serve import PtyServer
from mpitof.emulator.usb_backend import EmulatedUsbBackend

BOARD = {"seed": "1", "width": "32", "height": "24", "model": "ideal", "serial": "EMU-DISCOVER1"}
TIMEOUT_S = 0.2


class DeniedUsbBackend(EmulatedUsbBackend):
    """The board enumerates, but opening it is refused as libusb refuses it without the udev rule."""

    def open_device(self, dev):
        raise usb.core.USBError("Access denied (insufficient permissions)", -3, errno.EACCES)


def run_cli(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = main(list(argv))
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def ptys():
    """A pty served by the emulator and a pty that nothing answers on."""
    server = PtyServer(make_board("paper", dict(BOARD)))
    master, slave = os.openpty()
    try:
        yield server.path, os.ttyname(slave)
    finally:
        server.close()
        os.close(master)
        os.close(slave)


def test_usb_board_is_listed_with_vid_pid_serial_and_bus_address():
    backend = EmulatedUsbBackend(make_board("paper", dict(BOARD)), serial_number="EMU-USB-7")
    found = discover(usb_backend=backend, serial=False, emulators=False)
    assert found.notes == [] and found.skipped == []
    (board,) = found.devices
    assert board.kind == "usb" and board.accessible
    assert board.vid_pid == "1209:0001"
    assert board.serial_number == "EMU-USB-7"
    assert (board.bus, board.address) == (1, 1)
    assert board.url == "usb://1209:0001?serial=EMU-USB-7"
    table = format_table(found)
    assert "usb://1209:0001?serial=EMU-USB-7" in table and "bus 001 addr 001" in table


def test_usb_board_that_cannot_be_opened_is_listed_with_the_udev_hint():
    backend = DeniedUsbBackend(make_board("paper", dict(BOARD)), serial_number="EMU-USB-8")
    found = discover(usb_backend=backend, serial=False, emulators=False)
    (board,) = found.devices
    assert not board.accessible
    assert board.serial_number is None and board.url == "usb://1209:0001"
    assert "configs/99-mpitof.rules" in board.note and "plugdev" in board.note
    table = format_table(found).splitlines()
    assert "NOT ACCESSIBLE" in table[1]
    assert any(line.startswith("usb://1209:0001: permission denied: install the udev rule") for line in table)


def test_serial_probe_finds_the_board_and_skips_a_silent_port(ptys):
    served, silent = ptys
    found = discover(usb=False, emulators=False, ports=[], extra_ports=[served, silent], probe_timeout_s=TIMEOUT_S)
    (board,) = found.devices
    assert board.kind == "serial" and board.port == served
    assert board.url == f"serial://{served}"
    assert board.serial_number == "EMU-DISCOVER1" and board.firmware_version == "1.3.0"
    assert "32x24" in board.description
    assert found.skipped == [(silent, f"no answer to IDENTIFY within {TIMEOUT_S:g} s")]


def test_devices_json_lists_ports_and_emulator_urls(ptys):
    served, silent = ptys
    code, out, err = run_cli("devices", "--json", "--port", served, "--port", silent, "--timeout", str(TIMEOUT_S))
    assert code == 0, err
    listing = json.loads(out)
    serial = [d for d in listing["devices"] if d["kind"] == "serial" and d["port"] == served]
    assert len(serial) == 1 and serial[0]["serial_number"] == "EMU-DISCOVER1" and serial[0]["accessible"]
    emulators = {d["url"] for d in listing["devices"] if d["kind"] == "emulator"}
    assert {"emulator://paper", "emulator://flat"} <= emulators
    assert {"port": silent, "reason": f"no answer to IDENTIFY within {TIMEOUT_S:g} s"} in listing["skipped"]


def test_devices_table_and_bad_timeout(ptys):
    served, _ = ptys
    code, out, _ = run_cli("devices", "--no-emulators", "--port", served, "--timeout", "0.2s")
    assert code == 0
    header, *rows = out.splitlines()
    assert header.split() == ["KIND", "URL", "SERIAL", "WHERE", "WHAT"]
    assert any(row.split()[:3] == ["serial", f"serial://{served}", "EMU-DISCOVER1"] for row in rows), out
    code, _, err = run_cli("devices", "--timeout", "soon")
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "--timeout 'soon': expected seconds" in lines[0]


def test_devices_timeout_takes_a_unit_as_other_time_options_do(ptys):
    _, silent = ptys
    code, out, err = run_cli("devices", "--no-emulators", "--json", "--port", silent, "--timeout", "200ms")
    assert code == 0, err
    assert {"port": silent, "reason": "no answer to IDENTIFY within 0.2 s"} in json.loads(out)["skipped"]
