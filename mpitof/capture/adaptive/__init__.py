"""Adaptive sweeps: capture only the frequencies the scene needs.

See :mod:`mpitof.capture.adaptive.types` for the settings and each stage's
decision, :mod:`mpitof.capture.adaptive.loop` for the stage loop in memory, and
:mod:`mpitof.capture.adaptive.sweep` for the sweep written to a file
(:func:`adaptive_sweep`) and its resume (:func:`resume_adaptive_sweep`).
"""

from mpitof.capture.adaptive.loop import capture_stages, exposure_seconds
from mpitof.capture.adaptive.sweep import adaptive_sweep, resume_adaptive_sweep
from mpitof.capture.adaptive.types import AdaptiveResult, AdaptiveSettings, Planner, StageDecision

__all__ = [
    "AdaptiveResult",
    "AdaptiveSettings",
    "Planner",
    "StageDecision",
    "adaptive_sweep",
    "capture_stages",
    "exposure_seconds",
    "resume_adaptive_sweep",
]
