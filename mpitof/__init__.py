"""mpitof: acquisition driver, FPGA emulator and multi-path decomposition for a
multi-frequency time-of-flight camera.

The public API:

- :func:`open_camera` (URL -> :class:`Camera`), :class:`Frame`;
- :func:`load_sweep` (file -> :class:`Sweep`), :class:`SweepProgress`;
- :mod:`mpitof.solver` (``phasors``, ``decompose``), imported on first use.
"""

from __future__ import annotations

__version__ = "0.1.0"

#: Public names and the modules that hold them, imported on first use so that
#: ``import mpitof`` (and the ``mpitof`` command's start-up) stays light.
_LAZY = {
    "Sweep": "mpitof.capture.reader",
    "SweepProgress": "mpitof.capture.sweep",
    "load_sweep": "mpitof.capture.reader",
    "Camera": "mpitof.driver",
    "Frame": "mpitof.driver",
    "open_camera": "mpitof.driver",
}

__all__ = ["Camera", "Frame", "Sweep", "SweepProgress", "load_sweep", "open_camera", "solver", "__version__"]


def __getattr__(name: str):
    import importlib

    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    if name == "solver":  # scipy-heavy: import it only when asked for
        return importlib.import_module("mpitof.solver")
    raise AttributeError(f"module 'mpitof' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
