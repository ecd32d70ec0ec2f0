"""The photometric and electronic settings of the emulated pixel array.

:class:`SensorSettings` is what a scene file's ``[sensor]`` table holds and what
:class:`~mpitof.emulator.sensor.SensorModel` renders with.  It sits below both
:mod:`mpitof.emulator.scene` (which validates the table) and
:mod:`mpitof.emulator.sensor` (which uses it), so the sensor imports the scene and
never the other way round.  The model behind each setting and the reasons for the
defaults are in the Notes of :mod:`mpitof.emulator.sensor`.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class SensorSettings(BaseModel):
    """Photometric and electronic settings of the emulated PMD pixel array.

    See the Notes of :mod:`mpitof.emulator.sensor` for the model and the reasons
    behind the defaults.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    signal_rate_e_per_s: float = Field(default=5.6e6, gt=0.0, le=1.0e12)
    """Photo-electrons per second in each bucket's DC level from a return of Gamma = 1."""
    modulation_depth: float = Field(default=1.0, gt=0.0, le=1.0)
    """Modulation amplitude s0 of the light and the demodulation (1 = full)."""
    gain_e_per_count: float = Field(default=6.0, gt=0.0, le=1000.0)
    """Conversion gain of the readout, photo-electrons per ADC count."""
    offset_counts: float = Field(default=1000.0, ge=0.0, le=30000.0)
    """Black level added to every bucket, ADC counts."""
    read_noise_counts: float = Field(default=4.0, ge=0.0, le=1000.0)
    """Standard deviation of the Gaussian read noise, ADC counts."""
