"""Device URLs: one string names the board, a port or an emulator.

:func:`open_transport` maps a URL to a :class:`~mpitof.driver.transports.base.Transport`,
as pyserial's ``serial_for_url`` maps a scheme to a handler.  The scheme table is
:data:`SCHEMES`; ``docs/urls.md`` documents it with examples.

The ``emulator+*`` schemes build an emulated board and serve it through a real
transport path (a pty opened by pyserial, a TCP port opened by pyserial's
``socket://`` handler, or a pyusb backend found by ``usb.core.find``); the
transport returned owns that server and stops it on ``close()``.
"""

from __future__ import annotations

import re
import urllib.parse
from collections.abc import Callable
from typing import Any

from mpitof.driver.transports.base import Transport
from mpitof.errors import ConfigError, DeviceNotFound

#: The board's USB ID (pid.codes), used when a ``usb://`` URL gives none.
DEFAULT_USB_ID = (0x1209, 0x0001)
#: Scene an ``emulator*://`` URL without a host uses.
DEFAULT_SCENE = "paper"

#: scheme -> (example, what it opens).  ``docs/urls.md`` repeats this table.
SCHEMES: dict[str, tuple[str, str]] = {
    "emulator": ("emulator://paper?seed=1", "emulator, in-process (fastest; no I/O)"),
    "emulator+pty": ("emulator+pty://paper?seed=1", "emulator on a pseudo-terminal, via pyserial"),
    "emulator+tcp": ("emulator+tcp://paper?seed=1", "emulator on a loopback TCP port, via socket://"),
    "emulator+usb": ("emulator+usb://paper?seed=1", "emulator behind a pyusb backend, via usb.core.find"),
    "serial": ("serial:///dev/ttyUSB0?baudrate=3000000", "a serial port, via pyserial"),
    "socket": ("socket://127.0.0.1:7001", "a TCP byte stream, via pyserial's socket handler"),
    "rfc2217": ("rfc2217://host:7000", "a remote serial port (RFC 2217), via pyserial"),
    "usb": ("usb://1209:0001?serial=SN", "the board on USB bulk endpoints, via pyusb/libusb"),
    "replay": ("replay://captures/sweep.h5", "a recorded sweep file played back as a board, in-process"),
}

#: Query options of ``serial://`` URLs and how to parse each.
_SERIAL_OPTIONS: dict[str, Callable[[str], object]] = {}
_USB_ID = re.compile(r"^([0-9a-fA-F]{1,4}):([0-9a-fA-F]{1,4})$")


def _parse_bool(text: str) -> bool:
    lowered = text.lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"expected one of 1/0/true/false/yes/no/on/off, got {text!r}")


def _parse_baudrate(text: str) -> int:
    from mpitof.config import ascii_int

    value = ascii_int(text)
    if value <= 0:
        raise ValueError(f"must be a positive integer, got {value}")
    return value


_SERIAL_OPTIONS.update(baudrate=_parse_baudrate, rtscts=_parse_bool, xonxoff=_parse_bool)


def valid_schemes() -> str:
    """One line listing every scheme, for error messages."""
    return ", ".join(f"{name}://" for name in SCHEMES) + ", or a /dev/... path"


def query_options(url: str, query: str) -> dict[str, str]:
    """Parse a URL query into a dict; a repeated or empty key is a :class:`ConfigError`."""
    options: dict[str, str] = {}
    try:
        pairs = urllib.parse.parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query))
    except ValueError as exc:
        raise ConfigError(f"{url}: bad query string {query!r}: {exc}") from exc
    for key, value in pairs:
        if key in options:
            raise ConfigError(f"{url}: option {key!r} given twice")
        options[key] = value
    return options


def with_query_option(url: str, key: str, value: str) -> str:
    """``url`` with ``key=value`` appended to its query string."""
    parts = urllib.parse.urlsplit(url)
    pair = urllib.parse.urlencode({key: value})
    query = f"{parts.query}&{pair}" if parts.query else pair
    return urllib.parse.urlunsplit(parts._replace(query=query))


def _scheme_of(url: str) -> str:
    if "://" not in url:
        if url.startswith("/"):
            return "path"
        raise DeviceNotFound(f"{url!r} is not a device URL; use {valid_schemes()}")
    return url.split("://", 1)[0].lower()


def open_transport(url: str) -> Transport:
    """Open the transport a device URL names.

    Parameters
    ----------
    url : str
        One of the forms in :data:`SCHEMES` (see ``docs/urls.md``), or a plain
        device path such as ``/dev/ttyUSB0``.

    Returns
    -------
    Transport
        Open and ready; close it (or use it as a context manager) when done.

    Raises
    ------
    DeviceNotFound
        Unknown scheme (the message lists the valid ones), missing port, or no USB
        device with that VID:PID.
    DevicePermissionError
        The device exists but access is refused (udev rule not installed).
    ConfigError
        A malformed URL: bad USB ID, unknown or bad query option.
    DeviceError
        pyusb finds no libusb.
    """
    if not isinstance(url, str) or not url.strip():
        raise DeviceNotFound(f"empty device URL; use {valid_schemes()}")
    url = url.strip()
    scheme = _scheme_of(url)
    if scheme == "path":
        return _open_serial(url, url, {})
    if scheme not in SCHEMES:
        raise DeviceNotFound(f"unknown URL scheme {scheme + '://'!r} in {url!r}; use {valid_schemes()}")
    parts = urllib.parse.urlsplit(url)
    if scheme.startswith("emulator"):
        return _open_emulator(url, scheme, parts)
    if scheme == "replay":
        return _open_replay(url, parts)
    if scheme == "serial":
        port = parts.netloc + parts.path
        if not port:
            raise ConfigError(f"{url}: no port given; e.g. serial:///dev/ttyUSB0")
        return _open_serial(url, port, query_options(url, parts.query))
    if scheme in ("socket", "rfc2217"):
        return _open_serial(url, url, {})
    return _open_usb(url, parts)


def _open_serial(url: str, port: str, options: dict[str, str]) -> Transport:
    from mpitof.driver.transports.serial_port import SerialTransport

    # Each value has its parser's type (baudrate: int, rtscts/xonxoff: bool).
    kwargs: dict[str, Any] = {}
    for key, text in options.items():
        parse = _SERIAL_OPTIONS.get(key)
        if parse is None:
            raise ConfigError(
                f"{url}: unknown serial option {key!r}; valid: {', '.join(_SERIAL_OPTIONS)}"
            )
        try:
            kwargs[key] = parse(text)
        except ValueError as exc:
            raise ConfigError(f"{url}: option {key}: {exc}") from exc
    return SerialTransport(port, url=url, **kwargs)


def parse_usb_id(url: str, netloc: str) -> tuple[int, int]:
    """Return (VID, PID) from ``VVVV:PPPP`` hex, or the board's ID when empty."""
    if not netloc:
        return DEFAULT_USB_ID
    match = _USB_ID.match(netloc)
    if match is None:
        raise ConfigError(f"{url}: expected usb://VID:PID in hex, e.g. usb://1209:0001")
    return int(match.group(1), 16), int(match.group(2), 16)


def _open_usb(url: str, parts: urllib.parse.SplitResult) -> Transport:
    from mpitof.driver.transports.usb_bulk import UsbTransport

    vid, pid = parse_usb_id(url, parts.netloc)
    options = query_options(url, parts.query)
    unknown = set(options) - {"serial"}
    if unknown:
        raise ConfigError(f"{url}: unknown usb option(s) {sorted(unknown)}; valid: serial")
    return UsbTransport(vid, pid, serial_number=options.get("serial") or None, url=url)


def replay_path(url: str, parts: urllib.parse.SplitResult | None = None) -> str:
    """The file a ``replay://`` URL names: ``replay://dir/f.h5`` is the relative
    ``dir/f.h5``, ``replay:///abs/f.h5`` the absolute ``/abs/f.h5`` (%-escapes decoded).

    Raises
    ------
    ConfigError
        If the URL names no file.
    """
    parts = parts or urllib.parse.urlsplit(url)
    path = urllib.parse.unquote(parts.netloc + parts.path)
    if not path:
        raise ConfigError(f"{url}: no file given; e.g. {SCHEMES['replay'][0]}")
    return path


def _open_replay(url: str, parts: urllib.parse.SplitResult) -> Transport:
    from mpitof.driver.transports.inprocess import InProcessTransport
    from mpitof.emulator.replay import make_replay_board

    board = make_replay_board(replay_path(url, parts), query_options(url, parts.query), url=url)
    return InProcessTransport(board, url=url)


def _open_emulator(url: str, scheme: str, parts: urllib.parse.SplitResult) -> Transport:
    from mpitof.emulator import make_board, seed_of

    if parts.path not in ("", "/"):
        raise ConfigError(f"{url}: expected {scheme}://SCENE?OPTIONS, e.g. {SCHEMES[scheme][0]}")
    scene = parts.netloc or DEFAULT_SCENE
    # The in-process and USB paths can unplug the device (``on_disconnect``); a
    # pty or a TCP port cannot.
    unpluggable = scheme in ("emulator", "emulator+usb")
    options = query_options(url, parts.query)
    board = make_board(scene, options, disconnect_capable=unpluggable)
    if "seed" not in options:  # record the seed drawn, so the run can be repeated
        url = with_query_option(url, "seed", str(seed_of(board)))
    if scheme == "emulator":
        from mpitof.driver.transports.inprocess import InProcessTransport

        return InProcessTransport(board, url=url)
    if scheme == "emulator+usb":
        from mpitof.driver.transports.usb_bulk import UsbTransport
        from mpitof.emulator.usb_backend import PRODUCT_ID, VENDOR_ID, EmulatedUsbBackend

        backend = EmulatedUsbBackend(board, serial_number=board.serial_number)
        return UsbTransport(VENDOR_ID, PRODUCT_ID, backend=backend, url=url)

    from mpitof.driver.transports.serial_port import SerialTransport
    from mpitof.emulator.serve import PtyServer, TcpServer

    server = PtyServer(board) if scheme == "emulator+pty" else TcpServer(board)
    port = server.path if isinstance(server, PtyServer) else server.url
    return SerialTransport(port, url=url, on_close=[server.close])
