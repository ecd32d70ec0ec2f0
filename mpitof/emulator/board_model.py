"""Which physics an emulated board has: the ideal board, the real one, or a mix.

The ``model=ideal|real`` board option picks a whole set; ``correlation=``,
``fixed_pattern=`` and ``adc=`` override its pieces (:func:`mpitof.emulator.make_board`
parses them).  :class:`BoardPhysics` is the resolved choice, and
:meth:`BoardPhysics.parts` draws the board's hidden sensor properties from its
serial number, for :class:`~mpitof.emulator.sensor.SensorModel`.  The default model is the one constant
:data:`DEFAULT_BOARD_MODEL`.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict

from mpitof.emulator.adc import AdcCurve
from mpitof.emulator.fixed_pattern import FixedPattern
from mpitof.emulator.waveform import CorrelationWaveform
from mpitof.errors import SettingError

__all__ = ["ADC_MODELS", "BOARD_MODELS", "DEFAULT_BOARD_MODEL", "SWITCHES", "BoardPhysics"]

#: The values of the ``model`` board option.
BOARD_MODELS = ("ideal", "real")
#: The board model an ``emulator://`` URL gets without a ``model`` option.
DEFAULT_BOARD_MODEL = "real"
#: The values of the ``fixed_pattern`` board option.
SWITCHES = ("on", "off")
#: The values of the ``adc`` board option.
ADC_MODELS = ("linear", "real")


class BoardPhysics(BaseModel):
    """The physics of an emulated board's sensor, piece by piece.

    ``BoardPhysics()`` is the ideal board: a sinusoidal correlation, no fixed
    pattern (hence no thermal drift), a linear ADC; every frame is bit-identical
    to a board without these options.  :meth:`of_model` gives the named sets.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    correlation: Literal["sine", "square"] = "sine"
    """Correlation waveform (:mod:`mpitof.emulator.waveform`)."""
    fixed_pattern: bool = False
    """Per-pixel delay, gain, offset, tap mismatch and the delay's thermal drift
    (:mod:`mpitof.emulator.fixed_pattern`)."""
    adc: Literal["linear", "real"] = "linear"
    """``real``: the ADC bends above its linear limit (:mod:`mpitof.emulator.adc`)."""

    @classmethod
    def of_model(cls, model: str) -> BoardPhysics:
        """The physics of a named board model: ``ideal`` or ``real``.

        ``real`` is a square correlation, the board's fixed pattern with thermal
        drift, and the non-linear ADC.

        Raises
        ------
        SettingError
            If ``model`` is not one of ``ideal``, ``real``.
        """
        if model not in BOARD_MODELS:
            raise SettingError(f"model must be one of {', '.join(BOARD_MODELS)}, got {model!r}")
        if model == "ideal":
            return cls()
        return cls(correlation="square", fixed_pattern=True, adc="real")

    def parts(self, serial_number: str, height: int, width: int) -> dict[str, Any]:
        """The board's hidden sensor properties, as keyword arguments of ``SensorModel``.

        ``waveform``, ``fixed_pattern`` (None when off) and ``adc`` (None when
        linear), each drawn from the serial number (``for_board``), never from the
        scene, so one calibration serves every scene on the same board.

        Raises
        ------
        SettingError
            If ``height`` or ``width`` is not an integer >= 1.
        """
        return {
            "waveform": CorrelationWaveform.for_board(serial_number, self.correlation),
            "fixed_pattern": FixedPattern.for_board(serial_number, height, width) if self.fixed_pattern else None,
            "adc": AdcCurve.for_board(serial_number) if self.adc == "real" else None,
        }
