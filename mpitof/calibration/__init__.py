"""Calibration of the camera's own response h(f) from a flat target.

* :func:`estimate_response` (arrays in, :class:`ResponseEstimate` out) fits h(f)
  robustly from raw sweeps of a flat target at known distances;
* :func:`calibrate_sweeps` does it for captured :class:`~mpitof.capture.reader.Sweep`
  objects and returns a :class:`Calibration` carrying the board's identity;
* :func:`save_calibration` / :func:`load_calibration` keep it in an HDF5 file;
* :func:`response_for_sweep` checks that a calibration belongs to a sweep's board
  and frequencies and returns h(f) for the solver's ``calibration=`` argument;
* :func:`capture_phase_steps` and :func:`calibrate_phase_steps` make a calibration
  from a phase-step sweep (harmonics, pixel maps, temperature coefficient), and
  :func:`prepare` applies one to a sweep (:class:`CalibratedSweep`).

See ``docs/calibration.md``.
"""

from __future__ import annotations

from mpitof.calibration.apply import calibration_attributes, check_plan, response_for_sweep, sweep_identity
from mpitof.calibration.correct import CalibratedSweep, prepare
from mpitof.calibration.estimate import estimate_response
from mpitof.calibration.model import Calibration
from mpitof.calibration.phasestep import PhaseStepFrames, capture_phase_steps, supports_phase_steps
from mpitof.calibration.pixelmaps import PixelMaps
from mpitof.calibration.response import EstimationSettings, ResponseEstimate
from mpitof.calibration.stepfile import load_phase_steps, save_phase_steps
from mpitof.calibration.stepfit import PhaseStepEstimate, calibrate_phase_steps, estimate_phase_steps
from mpitof.calibration.store import load_calibration, save_calibration
from mpitof.calibration.target import calibrate_sweeps

__all__ = [
    "CalibratedSweep",
    "Calibration",
    "EstimationSettings",
    "PhaseStepEstimate",
    "PhaseStepFrames",
    "PixelMaps",
    "ResponseEstimate",
    "calibrate_phase_steps",
    "calibrate_sweeps",
    "capture_phase_steps",
    "estimate_phase_steps",
    "prepare",
    "supports_phase_steps",
    "calibration_attributes",
    "check_plan",
    "estimate_response",
    "load_calibration",
    "load_phase_steps",
    "response_for_sweep",
    "save_calibration",
    "save_phase_steps",
    "sweep_identity",
]
