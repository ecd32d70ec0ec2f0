"""The correlation waveform of the emulated pixel and its N-bucket sampling.

A PMD pixel correlates the returning light with its reference over one modulation
period; each bucket samples that periodic correlation at one phase offset.  With an
ideal sinusoidal drive and reference the correlation is a sinusoid (today's ideal
board).  The real board drives the lasers and the reference with square waves, so
the correlation is a triangle, whose odd harmonics the laser driver's and the
demodulation's bandwidth cut more the higher the modulation frequency.
:class:`CorrelationWaveform` holds that model and the board's hidden band-limit
corner (seeded by its serial, like :class:`~mpitof.emulator.response.SystemResponse`);
:func:`sample_buckets` and :func:`bucket_phasor` are the N-bucket sampling and its
DFT, general in N although the wire protocol carries 4 buckets.

Notes
-----
Let ``psi`` be the phase of the fundamental (travel plus system phase).  The
correlation, about its DC level, is

.. math::

    g(\\theta) = \\operatorname{Re} \\sum_{m \\in M} c_m(f)\\, W\\, e^{j m (\\theta + \\psi)},
    \\qquad c_1 = 1,

with ``W`` the fundamental's amplitude.  Bucket ``q = 0..N-1`` samples it at
``theta_q = 2 pi q / N`` (the sensor's ``+ q pi/2`` sign for N = 4).  The bucket
DFT at the fundamental's bin, scaled to match ``(m0 - m2) + j (m3 - m1)`` for N = 4,

.. math::

    z = \\frac{4}{N} \\sum_q m_q\\, e^{-j 2\\pi q / N}
      = 2 W \\Bigl[\\sum_{m \\equiv 1 \\ (N)} c_m e^{+j m \\psi}
          + \\sum_{m \\equiv -1 \\ (N)} \\overline{c_m}\\, e^{-j m \\psi}\\Bigr]

(for real ``W``), because ``sum_q exp(j (m - 1) theta_q)`` is ``N`` when
``m = 1 mod N`` and 0 otherwise.  With N = 4, harmonics 5, 9, ... land as
``exp(+j m psi)`` and 3, 7, ... as ``exp(-j m psi)``; with N = 8, 3 and 5 are
rejected and 7, 9 alias.

**Square correlation.**  The triangle's cosine series, normalised to its
fundamental, is ``t_m = 1/m^2`` for odd ``m`` (all positive: the triangle peaks at
zero lag).  The band limit is two first-order stages (laser driver and pixel
demodulation) at the board's corner ``f_c``, ``L(f) = (1 + j f / f_c)^-2``, and
harmonic ``m`` of frequency ``f`` passes it at ``m f``.  The fundamental's own
loss is the system response's roll-off, so the coefficients are relative to it:

.. math::

    c_m(f) = t_m \\frac{|L(m f)|}{|L(f)|}
             \\exp\\bigl(j [\\arg L(m f) - m \\arg L(f)]\\bigr),

the phase being the band limit's delay beyond the time shift that moves the
fundamental.  At 1 MHz, ``c_3 = 0.111`` and ``c_5 = 0.040``; both fall with ``f``.
"""

from __future__ import annotations

import math
import zlib
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from mpitof.errors import SettingError

__all__ = [
    "CORRELATIONS",
    "CorrelationWaveform",
    "bucket_phasor",
    "sample_buckets",
]

#: The correlation models the emulated board knows.
CORRELATIONS = ("sine", "square")

#: Range of the band-limit corners the emulated boards draw from their serial, Hz.
BOARD_CORNER_RANGE_HZ = (50.0e6, 70.0e6)


class CorrelationWaveform(BaseModel):
    """The shape of the pixel's correlation: an ideal sinusoid or a band-limited triangle.

    A property of the board, never of the scene; the host never reads it (only
    benchmarks and tests look at the truth, through :meth:`for_board`).
    See the module Notes for the model.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    correlation: Literal["sine", "square"] = "sine"
    """``sine``: ideal sinusoidal correlation; ``square``: square drive and reference."""
    band_limit_corner_hz: float = Field(default=60.0e6, gt=0.0, le=1.0e10)
    """Corner of each of the two first-order band-limit stages, Hz (``square`` only)."""
    max_harmonic: int = Field(default=15, ge=1, le=63)
    """Highest odd harmonic rendered (``square`` only)."""

    @classmethod
    def for_board(cls, serial_number: str, correlation: str = "sine") -> CorrelationWaveform:
        """The waveform of the emulated board with this serial number.

        The band-limit corner is drawn uniformly in 50..70 MHz, seeded by the CRC-32
        of the serial number (as :meth:`SystemResponse.for_board` seeds the PLL
        errors), so each board has its own and keeps it from run to run.

        Raises
        ------
        SettingError
            If ``correlation`` is not one of ``sine``, ``square``.
        """
        if correlation not in CORRELATIONS:
            raise SettingError(
                f"correlation must be one of {', '.join(CORRELATIONS)}, got {correlation!r}"
            )
        rng = np.random.default_rng([zlib.crc32(serial_number.encode("utf-8")), 0x5157])
        low, high = BOARD_CORNER_RANGE_HZ
        return cls(correlation=correlation, band_limit_corner_hz=float(rng.uniform(low, high)))  # type: ignore[arg-type]

    def harmonics(self) -> np.ndarray:
        """(M,) int64 ndarray of the rendered harmonic orders, ``[1]`` or ``[1, 3, 5, ...]``."""
        if self.correlation == "sine":
            return np.array([1], dtype=np.int64)
        return np.arange(1, self.max_harmonic + 1, 2, dtype=np.int64)

    def coefficients(self, frequency_hz: float | np.ndarray) -> np.ndarray:
        """Complex harmonic coefficients relative to the fundamental.

        Parameters
        ----------
        frequency_hz : float or (F,) float ndarray
            Modulation frequencies, Hz, each finite and > 0.

        Returns
        -------
        c : (..., M) complex128 ndarray
            ``c_m(f)`` for each order of :meth:`harmonics` (module Notes); the first
            column, ``c_1``, is 1.

        Raises
        ------
        SettingError
            If a frequency is not finite or not positive.
        """
        f = np.asarray(frequency_hz, dtype=np.float64)
        if not np.all(np.isfinite(f)) or np.any(f <= 0.0):
            raise SettingError("frequency_hz must be finite and > 0 Hz")
        return self._coefficients(f)

    def _coefficients(self, f: np.ndarray) -> np.ndarray:
        m = self.harmonics().astype(np.float64)
        if m.size == 1:
            return np.ones(f.shape + (1,), dtype=np.complex128)
        ratio = f[..., None] / self.band_limit_corner_hz
        band = (1.0 + 1j * m * ratio) ** -2 / ((1.0 + 1j * ratio) ** -2) ** m
        band *= np.abs((1.0 + 1j * ratio) ** -2) ** (m - 1.0)
        return band / m**2


def sample_buckets(dc: np.ndarray, terms: list[tuple[int, np.ndarray]], n_buckets: int) -> np.ndarray:
    """Sample a periodic correlation at ``N`` equally spaced phase offsets.

    Parameters
    ----------
    dc : (P,) float64 ndarray
        DC level of each pixel.
    terms : list of (int, (P,) complex128 ndarray)
        Harmonic order ``m >= 1`` and complex amplitude ``a_m`` of each term.
    n_buckets : int
        Number of buckets ``N >= 3``.

    Returns
    -------
    buckets : (N, P) float64 ndarray
        ``dc + sum_m Re(a_m exp(j m 2 pi q / N))`` for ``q = 0..N-1``.  Quarter
        turns use exact signs, so the 4-bucket sinusoid is ``dc + Re a``,
        ``dc - Im a``, ``dc - Re a``, ``dc + Im a`` to the last bit.

    Raises
    ------
    SettingError
        If ``n_buckets`` is not an integer >= 3.
    """
    if isinstance(n_buckets, bool) or not isinstance(n_buckets, (int, np.integer)) or n_buckets < 3:
        raise SettingError(f"n_buckets must be an integer >= 3, got {n_buckets!r}")
    out = np.empty((int(n_buckets), dc.size), dtype=np.float64)
    for q in range(int(n_buckets)):
        row = out[q]
        started = False
        for m, a in terms:
            cos, sin = _unit(m * q, int(n_buckets))
            # Re(a (cos + j sin)) = Re a cos - Im a sin, with exact 0/1 signs.
            for value, part in ((cos, a.real), (-sin, a.imag)):
                if value == 0.0:
                    continue
                if not started:
                    if value == 1.0:
                        np.add(dc, part, out=row)
                    elif value == -1.0:
                        np.subtract(dc, part, out=row)
                    else:
                        np.multiply(part, value, out=row)
                        row += dc
                    started = True
                elif value == 1.0:
                    row += part
                elif value == -1.0:
                    row -= part
                else:
                    row += value * part
        if not started:
            row[:] = dc
    return out


def bucket_phasor(buckets: np.ndarray) -> np.ndarray:
    """The fundamental's phasor of ``N`` buckets along axis 0.

    Parameters
    ----------
    buckets : (N, ...) real ndarray

    Returns
    -------
    z : (...) complex128 ndarray
        ``(4/N) sum_q m_q exp(-j 2 pi q / N)``; for N = 4 this is
        ``(m0 - m2) + j (m3 - m1)``, the sensor's phasor, and for every N a
        sinusoid ``Re(a exp(j theta_q))`` gives ``2 a``.
    """
    b = np.asarray(buckets, dtype=np.float64)
    n = b.shape[0]
    weights = np.exp(-2j * math.pi * np.arange(n) / n)
    return (4.0 / n) * np.tensordot(weights, b, axes=(0, 0))


def _unit(k: int, n: int) -> tuple[float, float]:
    """``(cos, sin)`` of ``2 pi k / n``, exact at quarter turns."""
    k %= n
    if (4 * k) % n == 0:
        return ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[4 * k // n]
    angle = 2.0 * math.pi * k / n
    return math.cos(angle), math.sin(angle)
