"""Model of the board's modulation PLL: integer ratios of a reference clock.

The Stratix III PLL multiplies its reference by ``M / N`` into the VCO and divides
the VCO by ``C`` (the PLL's output counter cascaded with a second counter, so low
frequencies such as 0.79 MHz are reachable).  The synthesized frequency is

.. math::

    f = f_{ref} \\frac{M}{N\\,C}

and, with integer M, N and C, usually differs slightly from the requested
``n * f0``.  That frequency is what the board reports and what the sensor sees.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from mpitof.errors import SettingError

#: Limits of the PLL (Stratix III figures, rounded).
M_RANGE = (1, 512)
N_RANGE = (1, 512)
C_RANGE = (1, 2048)
#: Allowed phase-frequency-detector input ``f_ref / N``, Hz.
PFD_RANGE_HZ = (5.0e6, 325.0e6)
#: Allowed VCO frequency ``f_ref * M / N``, Hz.
VCO_RANGE_HZ = (600.0e6, 1300.0e6)


@dataclass(frozen=True, slots=True)
class PllSetting:
    """One PLL setting and the frequency it synthesizes."""

    m: int
    """Feedback multiplier M."""
    n: int
    """Pre-divider N."""
    c: int
    """Output divider C."""
    reference_clock_hz: int
    """Reference clock, Hz."""

    @property
    def frequency_hz(self) -> float:
        """``reference_clock_hz * m / (n * c)``, correctly rounded to float64."""
        return (self.reference_clock_hz * self.m) / (self.n * self.c)

    @property
    def vco_hz(self) -> float:
        """VCO frequency ``reference_clock_hz * m / n``, Hz."""
        return (self.reference_clock_hz * self.m) / self.n


def best_setting(target_hz: int, reference_clock_hz: int) -> PllSetting:
    """The PLL setting closest to ``target_hz`` within the PLL's limits.

    Parameters
    ----------
    target_hz : int
        Wanted frequency, whole hertz, 1 Hz .. 650 MHz.
    reference_clock_hz : int
        Reference clock, whole hertz, 5 MHz .. 1 GHz.

    Returns
    -------
    PllSetting
        The setting with the smallest ``|f - target|``; among equal errors the one
        with the smallest N, then the smallest C.

    Raises
    ------
    SettingError
        If an argument is outside its range or no setting satisfies the limits.
    """
    if not 1 <= target_hz <= 650_000_000:
        raise SettingError(f"PLL target {target_hz} Hz outside 1 Hz..650 MHz")
    if not 5_000_000 <= reference_clock_hz <= 1_000_000_000:
        raise SettingError(f"PLL reference {reference_clock_hz} Hz outside 5 MHz..1 GHz")
    return _best_setting(int(target_hz), int(reference_clock_hz))


@functools.lru_cache(maxsize=4096)
def _best_setting(target_hz: int, ref_hz: int) -> PllSetting:
    n_lo = max(N_RANGE[0], int(np.ceil(ref_hz / PFD_RANGE_HZ[1])))
    n_hi = min(N_RANGE[1], int(ref_hz // PFD_RANGE_HZ[0]))
    n = np.arange(n_lo, n_hi + 1, dtype=np.int64)[:, None, None]
    c = np.arange(C_RANGE[0], C_RANGE[1] + 1, dtype=np.int64)[None, :, None]
    # The two integer M nearest the ideal one for each (N, C).
    m_floor = (target_hz * n * c) // ref_hz
    m = np.concatenate([m_floor, m_floor + 1], axis=2)
    vco = ref_hz * m  # * 1/N, compared exactly below
    ok = (
        (m >= M_RANGE[0])
        & (m <= M_RANGE[1])
        & (vco >= VCO_RANGE_HZ[0] * n)
        & (vco <= VCO_RANGE_HZ[1] * n)
    )
    if not ok.any():
        raise SettingError(
            f"no PLL setting reaches {target_hz} Hz from a {ref_hz} Hz reference within "
            f"M {M_RANGE}, N {N_RANGE}, C {C_RANGE}, VCO {VCO_RANGE_HZ} Hz"
        )
    nn, cc, mm = np.broadcast_arrays(n, c, m)
    nn, cc, mm = nn[ok], cc[ok], mm[ok]
    # |f - target| = |ref*M - target*N*C| / (N*C): exact integers, one rounding.
    error = np.abs(ref_hz * mm - target_hz * nn * cc) / (nn * cc)
    best = np.lexsort((mm, cc, nn, error))[0]
    return PllSetting(m=int(mm[best]), n=int(nn[best]), c=int(cc[best]), reference_clock_hz=ref_hz)
