"""The emulated board's 16-bit ADC: its range and its non-linearity near full scale.

A real pixel's readout chain compresses as the signal nears the top of the ADC
range.  :class:`AdcCurve` is that transfer curve: the identity up to
:data:`ADC_LINEAR_LIMIT_COUNTS`, then a smooth monotonic bend that leaves the
value at full scale 1-2 % low (the fraction drawn per board, seeded by its serial
like the other hidden properties of the board).  A host that wants linear samples
masks every bucket above :data:`ADC_LINEAR_LIMIT_COUNTS`.

Notes
-----
With the knee ``K = ADC_LINEAR_LIMIT_COUNTS`` and ``u = x - K`` for an analog
level ``x`` in counts,

.. math::

    y(x) = x \\quad (x \\le K), \\qquad
    y(x) = K + \\frac{u}{1 + u / s} \\quad (x > K),

continuous with its first derivative at the knee, strictly increasing
(``dy/dx = (1 + u/s)^-2 > 0``) and below the identity above it.  ``s`` is set by
the error at full scale ``e = full_scale_error_fraction``: with ``D = 65535 - K``
the deficit ``D^2 / (s + D)`` equals ``e * 65535``, so
``s = D^2 / (e * 65535) - D``.  The sensor rounds and clips ``y`` to 0..65535.
"""

from __future__ import annotations

import zlib

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

__all__ = ["ADC_LINEAR_LIMIT_COUNTS", "ADC_MAX_COUNTS", "AdcCurve"]

#: Largest value of the 16-bit ADC.
ADC_MAX_COUNTS = 65535
#: Counts up to which the real ADC is linear (82 % of full scale); mask above it.
ADC_LINEAR_LIMIT_COUNTS = 54_000
#: Range of the error at full scale the emulated boards draw, relative.
FULL_SCALE_ERROR_RANGE = (0.01, 0.02)


class AdcCurve(BaseModel):
    """Transfer curve of the ADC: linear to a knee, compressive above it (module Notes)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    full_scale_error_fraction: float = Field(default=0.015, ge=0.0, le=0.05)
    """How far below the identity the output is at 65535 counts in, relative (0 = linear)."""

    @classmethod
    def for_board(cls, serial_number: str) -> AdcCurve:
        """The ADC of the emulated board with this serial number.

        The error at full scale is drawn uniformly in 1..2 %, seeded by the CRC-32
        of the serial number; the knee is :data:`ADC_LINEAR_LIMIT_COUNTS` on every
        board.
        """
        rng = np.random.default_rng([zlib.crc32(serial_number.encode("utf-8")), 0xADC])
        return cls(full_scale_error_fraction=float(rng.uniform(*FULL_SCALE_ERROR_RANGE)))

    @property
    def linear(self) -> bool:
        """Whether the curve is the identity."""
        return self.full_scale_error_fraction == 0.0

    @property
    def softness_counts(self) -> float:
        """The curve's scale ``s`` of the module Notes, counts (infinite when linear)."""
        if self.linear:
            return float("inf")
        span = ADC_MAX_COUNTS - ADC_LINEAR_LIMIT_COUNTS
        return span**2 / (self.full_scale_error_fraction * ADC_MAX_COUNTS) - span

    def apply(self, counts: np.ndarray) -> np.ndarray:
        """The ADC's output for analog levels ``counts``, before rounding and clipping.

        Parameters
        ----------
        counts : array_like of float
            Analog levels in counts (any shape).

        Returns
        -------
        y : float64 ndarray, same shape
            ``y(x)`` of the module Notes; the identity at and below the knee, bit for bit.
        """
        out = np.array(counts, dtype=np.float64)
        self.compress(out)
        return out

    def compress(self, counts: np.ndarray) -> None:
        """Apply the curve to a float64 array in place (no checks)."""
        if self.linear:
            return
        over = counts > ADC_LINEAR_LIMIT_COUNTS
        if over.any():
            u = counts[over] - ADC_LINEAR_LIMIT_COUNTS
            counts[over] = ADC_LINEAR_LIMIT_COUNTS + u / (1.0 + u / self.softness_counts)
