"""Finding the boards that are plugged in: USB, serial ports that answer IDENTIFY,
and the emulator's scenes (``mpitof devices``).

:func:`discover` returns a :class:`Discovery`: one :class:`FoundDevice` per board or
emulator URL, each with the URL that opens it, plus the serial ports probed that
did not answer and notes (libusb missing).  Nothing is claimed: a USB board is
listed from its descriptors (a board whose open is refused is listed as not
accessible, with the udev hint), and a serial port is opened for one IDENTIFY with
a short timeout.  The probes run in parallel, each in its own thread, and the
whole search is bounded: a port that has not answered by the deadline is
reported as such and left behind.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Iterable, Sequence
from typing import Any

from mpitof.driver.urls import DEFAULT_USB_ID
from mpitof.errors import BoardNotResponding, DeviceError, DevicePermissionError, MpitofError

__all__ = ["DEFAULT_PROBE_TIMEOUT_S", "Discovery", "FoundDevice", "discover", "probe_serial_port"]

#: How long one serial port has to answer IDENTIFY, seconds.
DEFAULT_PROBE_TIMEOUT_S = 0.3
#: Extra time, beyond the probe timeout, before the whole serial search gives up, seconds.
_DEADLINE_MARGIN_S = 1.0
#: The udev hint for a board present but not accessible (docs/urls.md).
UDEV_HINT = (
    "permission denied: install the udev rule configs/99-mpitof.rules (see the README) "
    "and add yourself to the 'plugdev' group"
)


@dataclasses.dataclass(frozen=True)
class FoundDevice:
    """One board, port or emulator URL that :func:`discover` found.

    Attributes
    ----------
    kind : str
        ``"usb"``, ``"serial"`` or ``"emulator"``.
    url : str
        The device URL that opens it (``--device``, ``[device] url``).
    description : str
        What it is: the product, the port's description, the scene's description.
    serial_number : str or None
        The board's serial number (USB descriptor or IDENTIFY), when it could be read.
    firmware_version : str or None
        From IDENTIFY (serial ports only: a USB board is not opened).
    vid_pid : str or None
        ``VVVV:PPPP`` of a USB board.
    bus, address : int or None
        The USB bus number and device address.
    port : str or None
        The serial port's path.
    accessible : bool
        False when the board is present but opening it is refused.
    note : str
        Why it is not accessible (the udev hint), or another remark.
    """

    kind: str
    url: str
    description: str = ""
    serial_number: str | None = None
    firmware_version: str | None = None
    vid_pid: str | None = None
    bus: int | None = None
    address: int | None = None
    port: str | None = None
    accessible: bool = True
    note: str = ""

    def to_json(self) -> dict[str, Any]:
        """The fields as a JSON-ready dict."""
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class Discovery:
    """What :func:`discover` found.

    Attributes
    ----------
    devices : list of FoundDevice
        USB boards first, then serial ports that answered IDENTIFY, then emulator URLs.
    skipped : list of (str, str)
        Serial ports probed that are not a board: (port, why), e.g. no answer in time.
    notes : list of str
        One-line remarks on the search itself (libusb not installed).
    elapsed_s : float
        Wall-clock time the search took.
    """

    devices: list[FoundDevice]
    skipped: list[tuple[str, str]]
    notes: list[str]
    elapsed_s: float

    def to_json(self) -> dict[str, Any]:
        """``{"devices": [...], "skipped": [{"port", "reason"}], "notes": [...], "elapsed_s"}``."""
        return {
            "devices": [d.to_json() for d in self.devices],
            "skipped": [{"port": port, "reason": reason} for port, reason in self.skipped],
            "notes": list(self.notes),
            "elapsed_s": round(self.elapsed_s, 3),
        }


def discover(
    *,
    usb: bool = True,
    serial: bool = True,
    emulators: bool = True,
    usb_ids: Sequence[tuple[int, int]] = (DEFAULT_USB_ID,),
    usb_backend: Any = None,
    ports: Iterable[str] | None = None,
    extra_ports: Iterable[str] = (),
    probe_timeout_s: float = DEFAULT_PROBE_TIMEOUT_S,
) -> Discovery:
    """List the boards plugged in and the emulator URLs.

    Parameters
    ----------
    usb, serial, emulators : bool
        Which searches to run.
    usb_ids : sequence of (int, int)
        The VID:PID pairs to look for (the board's 1209:0001 by default).
    usb_backend : usb.backend.IBackend, optional
        The pyusb backend (libusb as usual by default; the emulator's in tests).
    ports : iterable of str, optional
        The serial ports to probe instead of those the system lists with hardware
        behind them (pyserial's ``list_ports``).
    extra_ports : iterable of str
        More ports (e.g. a pseudo-terminal) or ``socket://``/``serial://`` URLs to probe.
    probe_timeout_s : float
        How long each port has to answer IDENTIFY; the serial search as a whole
        ends at most about a second after that.

    Returns
    -------
    Discovery
    """
    started = time.monotonic()
    devices: list[FoundDevice] = []
    skipped: list[tuple[str, str]] = []
    notes: list[str] = []
    if usb:
        for vid, pid in usb_ids:
            try:
                devices.extend(_usb_boards(vid, pid, usb_backend))
            except DeviceError as exc:  # libusb missing, enumeration failed: a note, not an end
                notes.append(f"USB {vid:04x}:{pid:04x} not searched: {exc}")
    if serial:
        names = _serial_ports(ports, notes)
        names += [p for p in extra_ports if p not in names]
        found, missed = _probe_all(names, probe_timeout_s)
        devices.extend(found)
        skipped.extend(missed)
    if emulators:
        devices.extend(_emulator_urls())
    return Discovery(devices, skipped, notes, time.monotonic() - started)


def _usb_boards(vid: int, pid: int, backend: Any) -> list[FoundDevice]:
    from mpitof.driver.transports.usb_bulk import list_usb_devices

    found = []
    for entry in list_usb_devices(vid, pid, backend=backend):
        vid_pid = f"{vid:04x}:{pid:04x}"
        serial_number = entry["serial_number"]
        url = f"usb://{vid_pid}" + (f"?serial={serial_number}" if serial_number else "")
        found.append(FoundDevice(
            kind="usb",
            url=url,
            description="mpitof board" if (vid, pid) == DEFAULT_USB_ID else "USB device",
            serial_number=serial_number,
            vid_pid=vid_pid,
            bus=entry["bus"],
            address=entry["address"],
            accessible=bool(entry["accessible"]),
            note=UDEV_HINT if not entry["accessible"] else entry["error"],
        ))
    return found


def _serial_ports(ports: Iterable[str] | None, notes: list[str]) -> list[str]:
    if ports is not None:
        return list(ports)
    from mpitof.driver.transports.serial_port import list_serial_ports

    try:
        listed = list_serial_ports()
    except OSError as exc:  # a system without a serial subsystem pyserial can read
        notes.append(f"serial ports not listed: {exc}")
        return []
    return [device for device, _, hwid in listed if hwid != "n/a"]


def probe_serial_port(port: str, timeout_s: float = DEFAULT_PROBE_TIMEOUT_S) -> FoundDevice:
    """Open ``port`` (a path or a serial/socket URL), send IDENTIFY once, close it.

    Returns
    -------
    FoundDevice
        The board that answered; a port whose open is refused comes back with
        ``accessible=False`` and the udev hint.

    Raises
    ------
    BoardNotResponding
        If nothing answers within ``timeout_s``.
    MpitofError
        If the port cannot be opened (missing, busy) or the answer is not a board's.
    """
    from mpitof.driver import open_camera

    url = port if "://" in port else f"serial://{port}"
    try:
        with open_camera(url, timeout_s=timeout_s, retries=0) as camera:
            info = camera.info
    except DevicePermissionError:
        return FoundDevice(kind="serial", url=url, port=port, accessible=False, note=UDEV_HINT.replace(
            "'plugdev' group", "'dialout' group (a USB-serial adapter)"))
    kind = "the emulator" if info.is_emulator else "mpitof board"
    return FoundDevice(
        kind="serial",
        url=url,
        description=f"{kind}, {info.width}x{info.height}, protocol {info.protocol_version}",
        serial_number=info.serial_number,
        firmware_version=info.firmware_version,
        port=port,
    )


def _probe_all(ports: list[str], timeout_s: float) -> tuple[list[FoundDevice], list[tuple[str, str]]]:
    """Probe every port in its own daemon thread; stop waiting at the deadline."""
    results: dict[str, FoundDevice | str] = {}
    lock = threading.Lock()

    def probe(port: str) -> None:
        try:
            outcome: FoundDevice | str = probe_serial_port(port, timeout_s)
        except BoardNotResponding:
            outcome = f"no answer to IDENTIFY within {timeout_s:g} s"
        except MpitofError as exc:
            outcome = " ".join(str(exc).split())
        except Exception as exc:  # noqa: BLE001 - a port is skipped, never the end of the search
            outcome = f"{type(exc).__name__}: {exc}"
        with lock:
            results[port] = outcome

    threads = [threading.Thread(target=probe, args=(p,), name=f"probe {p}", daemon=True) for p in ports]
    for thread in threads:
        thread.start()
    deadline = time.monotonic() + timeout_s + _DEADLINE_MARGIN_S
    for thread in threads:
        thread.join(max(0.0, deadline - time.monotonic()))
    found: list[FoundDevice] = []
    missed: list[tuple[str, str]] = []
    with lock:
        for port in ports:
            outcome = results.get(port, f"no answer within {timeout_s + _DEADLINE_MARGIN_S:g} s (left behind)")
            if isinstance(outcome, FoundDevice):
                found.append(outcome)
            else:
                missed.append((port, outcome))
    return found, missed


def _emulator_urls() -> list[FoundDevice]:
    from mpitof.emulator.scene import Scene

    found = []
    for name in Scene.available():
        try:
            description = Scene.load(name).description
        except MpitofError:
            description = ""
        found.append(FoundDevice(kind="emulator", url=f"emulator://{name}", description=description))
    return found
