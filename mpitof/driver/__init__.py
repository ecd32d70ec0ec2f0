"""The host side: :func:`open_camera`, :class:`Camera` and what it hands out.

``open_camera(url)`` opens the transport the URL names (``docs/urls.md``) and
identifies the board behind it::

    with mpitof.open_camera("emulator://paper?seed=1") as cam:
        frame = cam.capture_frame(3, integration_time_us=47_000)
"""

from __future__ import annotations

from typing import Any

from mpitof.driver.camera import Camera
from mpitof.driver.models import BoardStatus, CameraInfo, Frame, Stats

__all__ = ["BoardStatus", "Camera", "CameraInfo", "Frame", "Stats", "open_camera"]


def open_camera(url: str, **camera_options: Any) -> Camera:
    """Open the device a URL names and return a :class:`Camera` (a context manager).

    Parameters
    ----------
    url : str
        A device URL: ``emulator://paper?seed=1``, ``usb://1209:0001``,
        ``serial:///dev/ttyUSB0?baudrate=3000000``, ``socket://host:port``,
        ``emulator+pty://paper``... (``docs/urls.md``).
    **camera_options
        Passed to :class:`Camera`: ``timeout_s``, ``retries``,
        ``reconnect_timeout_s``, ``backoff_s``.

    Raises
    ------
    DeviceNotFound
        Unknown scheme, missing port, no such device.
    DevicePermissionError
        The device exists but access is refused.
    ConfigError
        A malformed URL or a bad option.
    IncompatibleFirmware
        The board speaks another protocol version.
    BoardNotResponding
        Nothing answers IDENTIFY.
    """
    from mpitof.driver.urls import open_transport

    transport = open_transport(url)
    try:
        return Camera(transport, **camera_options)
    except BaseException:
        transport.close()
        raise
