"""mpitof: acquisition driver, FPGA emulator and multi-path decomposition for a
multi-frequency time-of-flight camera.

The public API:

- :func:`open_camera` (URL -> :class:`Camera`), :class:`Frame`;
- :func:`load_sweep` (file -> :class:`Sweep`), :class:`SweepProgress`;
- :mod:`mpitof.solver` (``phasors``, ``decompose``), imported on first use.
"""

from __future__ import annotations

__version__ = "0.1.0"

from mpitof.capture.sweep import Sweep, SweepProgress, load_sweep  # noqa: E402
from mpitof.driver import Camera, Frame, open_camera  # noqa: E402

__all__ = ["Camera", "Frame", "Sweep", "SweepProgress", "load_sweep", "open_camera", "solver", "__version__"]


def __getattr__(name: str):
    if name == "solver":  # scipy-heavy: import it only when asked for
        import importlib

        return importlib.import_module("mpitof.solver")
    raise AttributeError(f"module 'mpitof' has no attribute {name!r}")
