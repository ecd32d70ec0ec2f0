"""The per-pixel fixed-pattern errors of the emulated board, and the drift of its delay.

A real PMD array is not uniform: each pixel's signal reaches it along its own path
(a delay map of a few centimetres across the array), converts light with its own
gain (PRNU) and has its own dark offset (DSNU), and the pixel's two taps do not
collect equally.  The delay also drifts as the board warms up.
:class:`FixedPattern` holds those maps; like the
:class:`~mpitof.emulator.response.SystemResponse` and the
:class:`~mpitof.emulator.waveform.CorrelationWaveform` it belongs to the board and is
seeded by the CRC-32 of its serial number (:meth:`FixedPattern.for_board`).  The
host never reads it; only benchmarks and tests look at the truth.

Notes
-----
For pixel ``p``, bucket ``q = 0..N-1`` sampled at ``theta_q = 2 pi q / N``, with
``G_p = gain``, ``O_p = offset_counts``, ``tau_p = tap_gain`` and the board
temperature ``T`` (``T0 = 30`` C):

.. math::

    \\delta_p(T) = \\mathrm{delay}_p + \\alpha\\,(T - T_0), \\qquad
    \\psi_p = 4\\pi f\\,\\delta_p(T) / c_0

is added to the depth of every path of the pixel, so harmonic ``m`` of the
correlation sees ``m psi_p`` (the delay enters exactly like depth; ``alpha =
delay_temperature_coefficient_m_per_c``).  A pixel reads bucket ``q < N/2`` on tap
A and ``q >= N/2`` on tap B (``q`` and ``q + N/2`` in the same sub-exposure); with
``t_q = 1`` on tap A and ``tau_p`` on tap B the mean photo-electrons are

.. math::

    \\lambda_{q,p} = G_p\\, t_q \\bigl[D_p + \\textstyle\\sum_m
        \\operatorname{Re}\\bigl(a_{m,p}\\, e^{j m (\\theta_q + \\psi_p)}\\bigr)\\bigr]

(``D_p`` the pixel's DC level and ``a_m`` the harmonic amplitudes of the
:mod:`mpitof.emulator.sensor` Notes), and the count is ``o + O_p + N_q / g`` plus
the read noise, before the ADC (:mod:`mpitof.emulator.adc`).

**The phasor.**  For even ``N`` the odd harmonics change sign from ``q`` to
``q + N/2`` and the DC does not, so the tap mismatch scales the signal and leaks
the DC; the offset, common to all buckets, cancels.  With ``z0`` the phasor of the
same pixel with uniform taps, gain 1 and no delay, exactly (noise-free, before the
ADC curve)

.. math::

    z_p = \\frac{4}{N} \\sum_q m_q e^{-j\\theta_q}
        = G_p \\Bigl[\\frac{1 + \\tau_p}{2}\\, z_{0,p}(\\psi_p)
          + \\frac{4}{N} (1 - \\tau_p)\\, S_N\\, \\frac{D_p}{g}\\Bigr],
    \\qquad S_N = \\sum_{q < N/2} e^{-j 2\\pi q/N} = \\frac{2}{1 - e^{-j 2\\pi / N}},

where ``z0(psi)`` has every harmonic ``m`` turned by ``m psi_p``.  For N = 4,
``S_4 = 1 - j`` and the leak is ``G_p (tau_p - 1) (D_p / g) (-1 + j)`` counts; for
N = 8 it is ``G_p (1 - tau_p) (D_p / g) / (1 - exp(-j pi / 4))``, about
``(0.50 - 1.21 j)`` times ``(1 - tau_p) D_p / g``.  The leak is a per-pixel complex
constant times the DC level: it does not depend on the frequency or on the depth.

**Design values** (:meth:`FixedPattern.for_board`): the delay map is a smooth tilt
plus bowl across the array, of 1..3 cm peak-to-peak (drawn per board), plus 1 mm
rms of white per-pixel delay; PRNU 1 % rms (mean exactly 1); DSNU 3 counts rms
(mean exactly 0); tap mismatch 1 % rms about 1; ``alpha`` drawn in 1.5..3 mm per
degree C.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np

from mpitof.constants import SPEED_OF_LIGHT_M_S
from mpitof.errors import SettingError

__all__ = ["REFERENCE_TEMPERATURE_C", "FixedPattern"]

#: Board temperature at which the delay map holds as drawn (no drift), degrees C.
REFERENCE_TEMPERATURE_C = 30.0
#: Range of the smooth delay map's peak-to-peak the boards draw, metres.
DELAY_PEAK_TO_PEAK_RANGE_M = (0.01, 0.03)
#: Standard deviation of the white part of the delay map, metres.
DELAY_WHITE_RMS_M = 1.0e-3
#: Standard deviation of the pixel gain (PRNU), relative.
GAIN_RMS = 0.01
#: Standard deviation of the pixel offset (DSNU), ADC counts.
OFFSET_RMS_COUNTS = 3.0
#: Standard deviation of tap B's gain against tap A, relative.
TAP_GAIN_RMS = 0.01
#: Range of the delay's temperature coefficients the boards draw, metres per degree C.
DELAY_TEMPERATURE_COEFFICIENT_RANGE_M_PER_C = (1.5e-3, 3.0e-3)


@dataclass(frozen=True, eq=False)
class FixedPattern:
    """Per-pixel delay, gain, offset and tap mismatch of a board, and its delay drift.

    Every map is a ``(height, width)`` float64 array, or a 0-d array that holds for
    every pixel (:meth:`none`).  The arrays are copied and made read-only.  See
    the module Notes for the model.

    Attributes
    ----------
    delay_m : (H, W) float64 ndarray
        Extra depth-equivalent path length of each pixel, metres.
    gain : (H, W) float64 ndarray
        Gain of each pixel's photo-electrons, signal and DC (> 0).
    offset_counts : (H, W) float64 ndarray
        Offset added to every bucket of the pixel, ADC counts.
    tap_gain : (H, W) float64 ndarray
        Gain of tap B (buckets ``q >= N/2``) against tap A (> 0).
    delay_temperature_coefficient_m_per_c : float
        Drift of every pixel's delay, metres per degree C from 30 C.

    Raises
    ------
    SettingError
        If the maps are not all of one shape (2-D or 0-d), a value is not finite,
        a gain is not positive, or the coefficient is outside +-0.1 m per degree C.
    """

    delay_m: np.ndarray
    gain: np.ndarray
    offset_counts: np.ndarray
    tap_gain: np.ndarray
    delay_temperature_coefficient_m_per_c: float = 0.0

    def __post_init__(self) -> None:
        maps = {}
        for name in ("delay_m", "gain", "offset_counts", "tap_gain"):
            value = np.array(getattr(self, name), dtype=np.float64)
            if not np.all(np.isfinite(value)):
                raise SettingError(f"fixed pattern {name} must be finite")
            value.setflags(write=False)
            maps[name] = value
            object.__setattr__(self, name, value)
        shapes = {value.shape for value in maps.values()}
        if len(shapes) != 1 or len(next(iter(shapes))) not in (0, 2):
            raise SettingError(f"fixed pattern maps must share one (H, W) or () shape, got {sorted(shapes)}")
        if np.any(maps["gain"] <= 0.0) or np.any(maps["tap_gain"] <= 0.0):
            raise SettingError("fixed pattern gain and tap_gain must be > 0")
        alpha = float(self.delay_temperature_coefficient_m_per_c)
        if not (math.isfinite(alpha) and abs(alpha) <= 0.1):
            raise SettingError(
                f"delay_temperature_coefficient_m_per_c must be within +-0.1 m/C, got {alpha!r}"
            )
        object.__setattr__(self, "delay_temperature_coefficient_m_per_c", alpha)

    @classmethod
    def for_board(cls, serial_number: str, height: int, width: int) -> FixedPattern:
        """The fixed pattern of the emulated board with this serial number.

        Drawn from ``default_rng([crc32(serial), 0xF1ED])`` with the design values
        of the module Notes, on coordinates normalised to the array (so a smaller
        frame gets the same shape of map).  The same serial always gives the same
        maps; another serial other maps.

        Raises
        ------
        SettingError
            If ``height`` or ``width`` is not an integer >= 1.
        """
        for name, value in (("height", height), ("width", width)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise SettingError(f"{name} must be an integer >= 1, got {value!r}")
        rng = np.random.default_rng([zlib.crc32(serial_number.encode("utf-8")), 0xF1ED])
        y = np.linspace(-1.0, 1.0, height) if height > 1 else np.zeros(1)
        x = np.linspace(-1.0, 1.0, width) if width > 1 else np.zeros(1)
        yy, xx = np.meshgrid(y, x, indexing="ij")
        tilt = rng.normal(size=2)
        centre = rng.uniform(-0.5, 0.5, size=2)
        bowl = rng.choice((-1.0, 1.0)) * rng.uniform(0.5, 1.5)
        smooth = tilt[0] * yy + tilt[1] * xx + bowl * ((yy - centre[0]) ** 2 + (xx - centre[1]) ** 2)
        span = float(np.ptp(smooth))
        peak_to_peak = rng.uniform(*DELAY_PEAK_TO_PEAK_RANGE_M)
        smooth = smooth * (peak_to_peak / span) if span > 0.0 else np.zeros_like(smooth)
        delay = smooth - smooth.mean() + rng.normal(0.0, DELAY_WHITE_RMS_M, size=smooth.shape)
        gain = 1.0 + rng.normal(0.0, GAIN_RMS, size=smooth.shape)
        offset = rng.normal(0.0, OFFSET_RMS_COUNTS, size=smooth.shape)
        tap_gain = 1.0 + rng.normal(0.0, TAP_GAIN_RMS, size=smooth.shape)
        alpha = rng.uniform(*DELAY_TEMPERATURE_COEFFICIENT_RANGE_M_PER_C)
        return cls(
            delay_m=delay,
            gain=gain / gain.mean(),
            offset_counts=offset - offset.mean(),
            tap_gain=tap_gain,
            delay_temperature_coefficient_m_per_c=float(alpha),
        )

    @classmethod
    def none(cls) -> FixedPattern:
        """No fixed pattern: every pixel alike, no delay, no drift (the ideal board)."""
        return cls(delay_m=np.zeros(()), gain=np.ones(()), offset_counts=np.zeros(()), tap_gain=np.ones(()))

    @property
    def is_none(self) -> bool:
        """Whether this pattern changes nothing (as :meth:`none`)."""
        return self._no_delay and self._no_gain and not self.offset_counts.any()

    @property
    def _no_delay(self) -> bool:
        return self.delay_temperature_coefficient_m_per_c == 0.0 and not self.delay_m.any()

    @property
    def _no_gain(self) -> bool:
        return bool(np.all(self.gain == 1.0) and np.all(self.tap_gain == 1.0))

    def check_shape(self, height: int, width: int) -> None:
        """Raise SettingError unless the maps are ``(height, width)`` or 0-d."""
        shape = self.delay_m.shape
        if shape not in ((), (height, width)):
            raise SettingError(f"fixed pattern maps are {shape}, the frame is {(height, width)}")

    def crop(self, window: tuple[int, int, int, int]) -> FixedPattern:
        """The maps of the pixels of ``window`` (x0, x1, y0, y1, half-open) only
        (a 0-d pattern, :meth:`none`, is its own crop)."""
        if self.delay_m.ndim == 0:
            return self
        x0, x1, y0, y1 = window
        return FixedPattern(
            delay_m=self.delay_m[y0:y1, x0:x1],
            gain=self.gain[y0:y1, x0:x1],
            offset_counts=self.offset_counts[y0:y1, x0:x1],
            tap_gain=self.tap_gain[y0:y1, x0:x1],
            delay_temperature_coefficient_m_per_c=self.delay_temperature_coefficient_m_per_c,
        )

    def delay_at(self, temperature_c: float | None = None) -> np.ndarray:
        """Each pixel's delay at board temperature ``temperature_c`` (None: 30 C), metres.

        Returns ``delay_m + alpha (T - 30)``, of the maps' shape.
        """
        if temperature_c is None or self.delay_temperature_coefficient_m_per_c == 0.0:
            return self.delay_m
        drift = self.delay_temperature_coefficient_m_per_c * (temperature_c - REFERENCE_TEMPERATURE_C)
        return self.delay_m + drift

    # -- used by the renderer: no checks -------------------------------------------------

    def pixel_phase(self, frequency_hz: float, temperature_c: float | None) -> np.ndarray | None:
        """(P,) or 0-d phase ``psi_p`` of the fundamental, or None when there is no delay."""
        if self._no_delay:
            return None
        delay = self.delay_at(temperature_c).reshape(-1)
        return (4.0 * math.pi * frequency_hz / SPEED_OF_LIGHT_M_S) * delay

    def apply_gains(self, electrons: np.ndarray) -> None:
        """Scale (N, P) bucket electrons by the pixel gain and tap B's gain, in place."""
        if self._no_gain:
            return
        electrons *= self.gain.reshape(-1)
        tap_b = (electrons.shape[0] + 1) // 2
        electrons[tap_b:] *= self.tap_gain.reshape(-1)

    def apply_offsets(self, counts: np.ndarray) -> None:
        """Add the pixel offsets to (N, P) counts, in place."""
        if self.offset_counts.any():
            counts += self.offset_counts.reshape(-1)

    def mean_collection(self) -> np.ndarray | None:
        """(P,) or 0-d ``G_p (1 + tau_p) / 2``, the mean gain over both taps, or None when 1."""
        if self._no_gain:
            return None
        return np.reshape(self.gain * (1.0 + self.tap_gain) * 0.5, -1)

    def phasor_gain(self, frequency_hz: np.ndarray, temperature_c: float | None) -> np.ndarray | None:
        """(P, F) complex ``G_p (1 + tau_p)/2 exp(j psi_p(f))``, or None when it is 1."""
        if self._no_delay and self._no_gain:
            return None
        delay = np.reshape(self.delay_at(temperature_c), (-1, 1))
        phase = (4.0 * math.pi / SPEED_OF_LIGHT_M_S) * delay * frequency_hz[None, :]
        scale = np.reshape(self.gain * (1.0 + self.tap_gain) * 0.5, (-1, 1))
        return scale * np.exp(1j * phase)
