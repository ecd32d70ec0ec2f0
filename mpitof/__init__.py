"""mpitof: acquisition driver, FPGA emulator and multi-path decomposition for a
multi-frequency time-of-flight camera."""

from __future__ import annotations

__version__ = "0.1.0"

from mpitof.driver import Camera, Frame, open_camera  # noqa: E402
