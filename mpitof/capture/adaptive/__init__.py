"""Adaptive sweeps: capture only the frequencies the scene needs.

See :mod:`mpitof.capture.adaptive.types` for the settings and each stage's
decision, and :mod:`mpitof.capture.adaptive.loop` for the stage loop.
"""

from mpitof.capture.adaptive.loop import capture_stages, exposure_seconds
from mpitof.capture.adaptive.types import AdaptiveResult, AdaptiveSettings, Planner, StageDecision

__all__ = [
    "AdaptiveResult",
    "AdaptiveSettings",
    "Planner",
    "StageDecision",
    "capture_stages",
    "exposure_seconds",
]
