"""The photometric and electronic settings of the emulated pixel array.

:class:`SensorSettings` is what a scene file's ``[sensor]`` table holds and what
:class:`~mpitof.emulator.sensor.SensorModel` renders with.  It sits below both
:mod:`mpitof.emulator.scene` (which validates the table) and
:mod:`mpitof.emulator.sensor` (which uses it), so the sensor imports the scene and
never the other way round.  The model behind each setting is in the Notes of
:mod:`mpitof.emulator.sensor`, the reasons for the defaults in :class:`SensorSettings`.  The checks of the
sensor's per-request arguments (frequency, integration time, counts) live here too,
beside the settings they go with.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from mpitof.constants import MAX_INTEGRATION_TIME_US, MIN_INTEGRATION_TIME_US
from mpitof.emulator.response import MAX_RESPONSE_FREQUENCY_HZ
from mpitof.errors import SettingError


class SensorSettings(BaseModel):
    """Photometric and electronic settings of the emulated PMD pixel array.

    See the Notes of :mod:`mpitof.emulator.sensor` for the model.

    Notes
    -----
    **Defaults.**  ``signal_rate_e_per_s = 5.6e6``, ``gain_e_per_count = 6``,
    ``offset_counts = 1000``, ``read_noise_counts = 4``, ``modulation_depth = 1``.  At the
    paper's 47 ms the brightest pixel of the paper scene peaks near 47,000 counts (about
    72 % of the range, nothing saturates) and its weakest return, the wall's lettering
    seen through both sheets, keeps a per-frequency SNR ``|a|^2 / E|n|^2`` above 26 dB
    at 61 MHz.  The ADC range (65535 counts x 6 e-/count = 393,000 e-) is taken to be
    below the pixel's full well, so the ADC is what saturates: from about 1.4 times the
    paper's integration time (66 ms) the brightest buckets of the paper scene reach 65535.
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


def check_frequency(frequency_hz: float) -> None:
    """Raise SettingError unless the frequency is a number in (0, 1e9] Hz."""
    try:
        value = float(frequency_hz)
    except (TypeError, ValueError):
        raise SettingError(f"frequency_hz must be a number, got {frequency_hz!r}") from None
    if not (math.isfinite(value) and 0.0 < value <= MAX_RESPONSE_FREQUENCY_HZ):
        raise SettingError(
            f"frequency_hz must be in (0, {MAX_RESPONSE_FREQUENCY_HZ:g}] Hz, got {frequency_hz!r}"
        )


def check_integration(integration_time_us: float) -> None:
    """Raise SettingError unless the integration time is a number in [1, 1e6] us."""
    try:
        value = float(integration_time_us)
    except (TypeError, ValueError):
        raise SettingError(
            f"integration_time_us must be a number, got {integration_time_us!r}"
        ) from None
    if not (math.isfinite(value) and MIN_INTEGRATION_TIME_US <= value <= MAX_INTEGRATION_TIME_US):
        raise SettingError(
            f"integration_time_us must be in [{MIN_INTEGRATION_TIME_US:g}, "
            f"{MAX_INTEGRATION_TIME_US:g}] us, got {integration_time_us!r}"
        )


def check_count(name: str, value: int) -> None:
    """Raise SettingError unless ``value`` is an integer >= 0."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise SettingError(f"{name} must be an integer >= 0, got {value!r}")


def check_buckets(n_buckets: int) -> None:
    """Raise SettingError unless ``n_buckets`` is an integer >= 3 (the sampling needs three)."""
    if isinstance(n_buckets, bool) or not isinstance(n_buckets, (int, np.integer)) or n_buckets < 3:
        raise SettingError(f"n_buckets must be an integer >= 3, got {n_buckets!r}")


#: Board temperatures the sensor accepts, degrees C (the protocol's plausible range).
TEMPERATURE_RANGE_C = (-60.0, 150.0)


def check_temperature(temperature_c: float | None) -> None:
    """Raise SettingError unless the temperature is None or a number in [-60, 150] C."""
    if temperature_c is None:
        return
    try:
        value = float(temperature_c)
    except (TypeError, ValueError):
        raise SettingError(f"temperature_c must be a number, got {temperature_c!r}") from None
    low, high = TEMPERATURE_RANGE_C
    if not (math.isfinite(value) and low <= value <= high):
        raise SettingError(f"temperature_c must be in [{low:g}, {high:g}] C, got {temperature_c!r}")


def check_request(
    frequency_hz: float, integration_time_us: float, n_buckets: int, temperature_c: float | None
) -> None:
    """Raise SettingError unless the frequency, integration time, bucket count and temperature are valid."""
    check_frequency(frequency_hz)
    check_integration(integration_time_us)
    check_buckets(n_buckets)
    check_temperature(temperature_c)


def check_exposure(frequency_index: int, exposure_number: int, time_s: float, phase_shift_rad: float) -> None:
    """Raise SettingError unless the indices are integers >= 0, ``time_s`` is finite and
    >= 0 and ``phase_shift_rad`` is finite."""
    check_count("frequency_index", frequency_index)
    check_count("exposure_number", exposure_number)
    if not (math.isfinite(time_s) and time_s >= 0.0):
        raise SettingError(f"time_s must be a finite number >= 0, got {time_s!r}")
    if not math.isfinite(phase_shift_rad):
        raise SettingError(f"phase_shift_rad must be a finite number, got {phase_shift_rad!r}")
