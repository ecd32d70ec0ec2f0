"""The camera's own frequency response, which the emulator applies and the solver
never sees.

A real multi-frequency ToF system adds to every path a delay from its cables and
electronics (the paper measured a fixed 18.56 m offset), loses demodulation contrast
as the modulation frequency rises, and its PLL puts a small fixed phase error on each
synthesized frequency.  :class:`SystemResponse` models all three as one complex gain
per frequency, ``h(f)``; calibration on the host side divides it out again.
"""

from __future__ import annotations

import math
import zlib

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from mpitof.constants import BASE_FREQUENCY_HZ, SPEED_OF_LIGHT_M_S
from mpitof.errors import SettingError

#: Highest frequency, Hz, for which :meth:`SystemResponse.h` is defined.
MAX_RESPONSE_FREQUENCY_HZ = 1.0e9


class SystemResponse(BaseModel):
    """Complex per-frequency gain ``h(f)`` of the emulated camera.

    Notes
    -----
    .. math::

        h(f) = c(f)\\,\\exp\\bigl(j\\,[4\\pi f L / c_0 + \\epsilon(f)]\\bigr),
        \\qquad c(f) = \\frac{1}{\\sqrt{1 + (f/f_c)^2}}

    with ``L = cable_offset_m``, ``f_c = rolloff_corner_hz`` (``c(f) = 1`` when it is
    ``None``) and ``epsilon(f)`` a fixed pseudo-random phase error drawn from a normal
    distribution of standard deviation ``pll_phase_error_rad_rms``.  The error belongs
    to the frequency index ``n = round(f / f0)`` (f0 = 0.7937 MHz) and is seeded by
    ``(pll_phase_seed, n)``, so a frequency the PLL synthesizes a few hertz off its
    nominal value keeps the same error, and each index keeps its error from run to run.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    cable_offset_m: float = Field(default=18.56, ge=-1000.0, le=1000.0)
    """Extra round-trip-equivalent path length added to every path, metres."""
    rolloff_corner_hz: float | None = Field(default=80.0e6, gt=0.0, le=1.0e10)
    """Corner frequency f_c of the contrast roll-off, Hz; ``None`` for no roll-off."""
    pll_phase_error_rad_rms: float = Field(default=0.01, ge=0.0, le=0.5)
    """Standard deviation of the fixed per-frequency PLL phase error, radians."""
    pll_phase_seed: int = Field(default=0, ge=0)
    """Seed of the per-frequency PLL phase errors."""

    @classmethod
    def for_board(cls, serial_number: str) -> SystemResponse:
        """The response of the emulated board with this serial number.

        Every emulated board has the design cable offset and roll-off, and its own
        fixed PLL phase errors, seeded by its serial number (CRC-32 of its UTF-8
        text), the way two real boards differ in their PLL errors.  The response
        belongs to the board, never to the scene in front of it, so a calibration
        taken on one scene applies to every scene on the same board.
        """
        return cls(pll_phase_seed=zlib.crc32(serial_number.encode("utf-8")))

    @classmethod
    def none(cls) -> SystemResponse:
        """Return the identity response: ``h(f) = 1`` for every frequency."""
        return cls(cable_offset_m=0.0, rolloff_corner_hz=None, pll_phase_error_rad_rms=0.0)

    def h(self, frequency_hz: float | np.ndarray) -> np.ndarray:
        """Complex gain at each frequency.

        Parameters
        ----------
        frequency_hz : float or (F,) float ndarray
            Modulation frequencies, Hz, each in [0, 1e9].

        Returns
        -------
        h : complex128 ndarray, same shape as ``frequency_hz``
            ``c(f) * exp(1j * phi_sys(f))``.

        Raises
        ------
        SettingError
            If a frequency is not finite or outside [0, 1e9] Hz.
        """
        f = np.asarray(frequency_hz, dtype=np.float64)
        if not np.all(np.isfinite(f)) or np.any(f < 0.0) or np.any(f > MAX_RESPONSE_FREQUENCY_HZ):
            raise SettingError(
                f"frequency_hz must be finite and in [0, {MAX_RESPONSE_FREQUENCY_HZ:g}] Hz"
            )
        return self._h(f)

    def contrast(self, frequency_hz: np.ndarray) -> np.ndarray:
        """Demodulation contrast ``c(f) = |h(f)|`` (same shape as ``frequency_hz``)."""
        f = np.asarray(frequency_hz, dtype=np.float64)
        if self.rolloff_corner_hz is None:
            return np.ones_like(f)
        return 1.0 / np.sqrt(1.0 + (f / self.rolloff_corner_hz) ** 2)

    def _h(self, f: np.ndarray) -> np.ndarray:
        phase = 4.0 * math.pi * f * self.cable_offset_m / SPEED_OF_LIGHT_M_S
        if self.pll_phase_error_rad_rms > 0.0:
            phase = phase + self._pll_phase_error(f)
        return self.contrast(f) * np.exp(1j * phase)

    def _pll_phase_error(self, f: np.ndarray) -> np.ndarray:
        index = np.rint(f / BASE_FREQUENCY_HZ).astype(np.int64)
        unique, inverse = np.unique(index, return_inverse=True)
        draws = np.array(
            [_unit_normal(self.pll_phase_seed, int(n)) for n in unique.ravel()], dtype=np.float64
        )
        return self.pll_phase_error_rad_rms * draws[inverse].reshape(f.shape)


_UNIT_NORMAL_CACHE: dict[tuple[int, int], float] = {}


def _unit_normal(seed: int, index: int) -> float:
    """One standard normal draw fixed by ``(seed, index)``."""
    key = (seed, index)
    value = _UNIT_NORMAL_CACHE.get(key)
    if value is None:
        value = float(np.random.default_rng([seed, index]).standard_normal())
        _UNIT_NORMAL_CACHE[key] = value
    return value
