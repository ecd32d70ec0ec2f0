"""The camera in Bluesky plans: an ophyd-async detector, two back ends and a soft
motor for the emulated scene (``pip install 'mpitof[bluesky]'``; ``docs/bluesky.md``).

::

    from bluesky import RunEngine
    import bluesky.plans as bp
    from ophyd_async.core import init_devices
    from mpitof.bluesky import DirectBackend, SceneMotor, SweepSettings, TofDetector

    RE = RunEngine()
    backend = DirectBackend("emulator://small-sheet?width=32&height=24", "captures/")
    settings = SweepSettings(frequencies="8,16,24,32,40,48,56,64,72", integration_time_us=2000, max_components=2)
    with init_devices():
        tof = TofDetector(backend, settings)
        sheet = SceneMotor(backend, "sheet_distance_m")
    RE(bp.scan([tof], sheet, 0.3, 1.3, 5))

Each trigger is one sweep, one HDF5 file; the documents point at its arrays
(StreamResource and StreamDatum).  :class:`DaemonBackend` takes the sweeps through
a running capture daemon instead, which keeps the board.
"""

from __future__ import annotations

from mpitof.extras import needs

with needs("bluesky", "mpitof.bluesky"):
    import bluesky  # noqa: F401
    import event_model  # noqa: F401
    import ophyd_async  # noqa: F401

from mpitof.bluesky.backends import DaemonBackend, DirectBackend, SweepOutcome, SweepSettings  # noqa: E402
from mpitof.bluesky.detector import TofDetector, abort_reason_wrapper, first_layer_depth  # noqa: E402
from mpitof.bluesky.motor import SceneMotor  # noqa: E402

__all__ = [
    "DaemonBackend",
    "DirectBackend",
    "SceneMotor",
    "SweepOutcome",
    "SweepSettings",
    "TofDetector",
    "abort_reason_wrapper",
    "first_layer_depth",
]
