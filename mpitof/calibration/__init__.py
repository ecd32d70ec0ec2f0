"""Calibration of the camera's own response h(f) from a flat target.

* :func:`estimate_response` (arrays in, :class:`ResponseEstimate` out) fits h(f)
  robustly from raw sweeps of a flat target at known distances;
* :func:`calibrate_sweeps` does it for captured :class:`~mpitof.capture.reader.Sweep`
  objects and returns a :class:`Calibration` carrying the board's identity;
* :func:`save_calibration` / :func:`load_calibration` keep it in an HDF5 file;
* :func:`response_for_sweep` checks that a calibration belongs to a sweep's board
  and frequencies and returns h(f) for the solver's ``calibration=`` argument.

See ``docs/calibration.md``.
"""

from __future__ import annotations

from mpitof.calibration.apply import calibration_attributes, check_plan, response_for_sweep, sweep_identity
from mpitof.calibration.estimate import estimate_response
from mpitof.calibration.model import Calibration
from mpitof.calibration.response import EstimationSettings, ResponseEstimate
from mpitof.calibration.store import load_calibration, save_calibration
from mpitof.calibration.target import calibrate_sweeps

__all__ = [
    "Calibration",
    "EstimationSettings",
    "ResponseEstimate",
    "calibrate_sweeps",
    "calibration_attributes",
    "check_plan",
    "estimate_response",
    "load_calibration",
    "response_for_sweep",
    "save_calibration",
    "sweep_identity",
]
