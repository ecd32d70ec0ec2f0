"""The frequency grid of a sweep: integer indices n of f_n ~ n * f0, and what follows.

The board reports the frequencies it actually synthesized; they sit close to, but
not exactly on, ``n * f0``.  :class:`FrequencyGrid` recovers the integer indices,
the spacing ``g * f0`` of the grid (``g`` the gcd of the index differences, so any
subset of indices works: gaps, not starting at 1), the unambiguous depth range and
the Rayleigh resolution.  The nominal grid serves the FFT stages; the actual
frequencies serve the model fits.

Read-back frequencies are not exact multiples of one frequency, so a phase
``theta`` and its shift by the nominal period ``2 pi / g`` are two slightly
different models.  The *period* of the grid is the shift that maps the model
onto itself best: ``P`` minimising ``sum_n (P nu_n - 2 pi n / g - c)^2`` over
``P`` and a constant ``c`` (which the complex amplitude absorbs).  On an exact
grid ``nu_n = n`` it is ``2 pi / g``; on the emulated board's PLL frequencies it
makes the range 188.868 m instead of the nominal 188.858 m.  What is left,
``alias_mismatch``, is the largest phase error of a path moved by one period:
where it is not negligible the solver tells the aliases apart by their residual
under the exact model (:mod:`mpitof.solver.refine`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import reduce

import numpy as np

from mpitof.constants import BASE_FREQUENCY_HZ, SPEED_OF_LIGHT_M_S
from mpitof.errors import SolverError

#: Default tolerance on ``|f / (n f0) - 1|`` for a frequency to count as on the grid.
DEFAULT_FREQUENCY_RTOL = 1e-3


@dataclass(frozen=True, eq=False)
class FrequencyGrid:
    """Integer frequency indices behind a set of measured modulation frequencies.

    Build it with :meth:`from_frequencies`.  The phase per unit index,
    ``theta = 4 pi f0 d / c``, is the solver's internal depth coordinate: a
    component at depth ``d`` contributes ``exp(1j * theta * nu)`` with
    ``nu = f / f0`` (``nu`` is ``n`` plus a small PLL error).

    Attributes
    ----------
    frequency_hz : (F,) float64 ndarray
        The frequencies as given (sweep order is kept).
    base_frequency_hz : float
        f0, Hz.
    index : (F,) int64 ndarray
        ``n = round(f / f0)`` for each frequency.
    nu : (F,) float64 ndarray
        ``f / f0``: the actual frequency in units of f0.
    step : int
        ``g``, the gcd of the index differences; the grid spacing is ``g * f0``.
    first_index : int
        Smallest index ``n_min``.
    positions : (F,) int64 ndarray
        ``(n - n_min) / g``: each frequency's place on the grid ``0 .. span - 1``.
    span : int
        Number of grid places from the smallest to the largest index.
    theta_period : float
        ``P``, the period of ``theta`` fitted to the actual frequencies, radians
        (``2 pi / g`` on an exact grid).
    alias_phase : float
        Moving a path by one period down (``theta - P``) multiplies its amplitude
        by ``exp(1j * alias_phase)`` (``2 pi n_min / g`` on an exact grid).
    alias_mismatch : float
        ``max_n |P nu_n - 2 pi n / g - c|``, radians: how far a path moved by one
        period is from an exact alias (0 on an exact grid).
    """

    frequency_hz: np.ndarray
    base_frequency_hz: float
    index: np.ndarray
    nu: np.ndarray
    step: int
    first_index: int
    positions: np.ndarray
    span: int
    theta_period: float
    alias_phase: float
    alias_mismatch: float

    @classmethod
    def from_frequencies(
        cls,
        frequency_hz: np.ndarray,
        *,
        base_frequency_hz: float = BASE_FREQUENCY_HZ,
        frequency_rtol: float = DEFAULT_FREQUENCY_RTOL,
    ) -> FrequencyGrid:
        """Infer the grid from measured frequencies.

        Parameters
        ----------
        frequency_hz : (F,) array_like of float
            Modulation frequencies, Hz, finite and > 0, F >= 2, in any order.
        base_frequency_hz : float, optional
            f0, Hz, > 0 (default 0.7937 MHz).
        frequency_rtol : float, optional
            Largest allowed ``|f / (n f0) - 1|``, in (0, 0.1] (default 1e-3; the
            board's PLL errors are below 1e-4).

        Returns
        -------
        FrequencyGrid

        Raises
        ------
        SolverError
            If a frequency is not finite or not > 0, lies off the ``n * f0`` grid,
            two frequencies share an index, fewer than two are given, or an argument
            is out of range.
        """
        f0 = _positive_float("base_frequency_hz", base_frequency_hz)
        rtol = _positive_float("frequency_rtol", frequency_rtol)
        if rtol > 0.1:
            raise SolverError(f"frequency_rtol must be in (0, 0.1], got {frequency_rtol!r}")
        try:
            f = np.array(frequency_hz, dtype=np.float64, copy=True)
        except (TypeError, ValueError):
            raise SolverError("frequency_hz must be a 1-D array of numbers") from None
        if f.ndim != 1 or f.size < 2:
            raise SolverError(
                f"frequency_hz must be a 1-D array of at least 2 frequencies, got shape {f.shape}"
            )
        if not np.all(np.isfinite(f)) or np.any(f <= 0.0):
            raise SolverError("frequency_hz must be finite and > 0 Hz")
        nu = f / f0
        n = np.rint(nu).astype(np.int64)
        bad = (n < 1) | (np.abs(nu / np.maximum(n, 1) - 1.0) > rtol)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise SolverError(
                f"frequency {f[i]:.6g} Hz is off the n*f0 grid (f0 = {f0:.6g} Hz): "
                f"nearest index n = {max(int(n[i]), 1)}, allowed relative error {rtol:g}"
            )
        unique, counts = np.unique(n, return_counts=True)
        if np.any(counts > 1):
            dup = int(unique[np.argmax(counts > 1)])
            raise SolverError(f"two frequencies share the grid index n = {dup}")
        n_min = int(n.min())
        step = reduce(math.gcd, (int(v) for v in (n - n_min)), 0)
        positions = (n - n_min) // step
        span = int(positions.max()) + 1
        period, phase, mismatch = _fit_period(nu, n, int(step))
        f.setflags(write=False)
        for arr in (n, nu, positions):
            arr.setflags(write=False)
        return cls(
            frequency_hz=f,
            base_frequency_hz=f0,
            index=n,
            nu=nu,
            step=int(step),
            first_index=n_min,
            positions=positions,
            span=span,
            theta_period=period,
            alias_phase=phase,
            alias_mismatch=mismatch,
        )

    @property
    def size(self) -> int:
        """Number of frequencies F."""
        return int(self.frequency_hz.size)

    @property
    def depth_range_m(self) -> float:
        """Unambiguous depth range, metres: depths live in [0, this).

        ``theta_period * c / (4 pi f0)``: ``c / (2 g f0)`` on an exact grid, and
        ``c / (2 g f0')`` with ``f0'`` the spacing fitted to the actual frequencies.
        """
        return self.theta_period * self.metres_per_radian

    @property
    def nominal_theta_period(self) -> float:
        """Period of ``theta`` on the nominal grid, ``2 pi / g`` (the FFT's)."""
        return 2.0 * math.pi / self.step

    @property
    def exact_aliases(self) -> bool:
        """True when a path and its shift by one period are the same model (to 1e-9 rad)."""
        return self.alias_mismatch <= 1e-9

    @property
    def rayleigh_m(self) -> float:
        """Rayleigh resolution ``c / (2 g f0 span)``, metres (2.45 m for n = 1..77)."""
        return self.depth_range_m / self.span

    @property
    def metres_per_radian(self) -> float:
        """``c / (4 pi f0)``: depth per unit of ``theta``, metres."""
        return SPEED_OF_LIGHT_M_S / (4.0 * math.pi * self.base_frequency_hz)

    @property
    def is_nominal(self) -> bool:
        """True when every frequency is exactly ``n * f0``."""
        return bool(np.all(self.nu == self.index))

    def theta_from_depth(self, depth_m: np.ndarray) -> np.ndarray:
        """``theta = depth / metres_per_radian``, elementwise."""
        return np.asarray(depth_m, dtype=np.float64) / self.metres_per_radian

    def depth_from_theta(self, theta: np.ndarray) -> np.ndarray:
        """Depth in [0, depth_range_m) of ``theta`` (wrapped modulo the period)."""
        wrapped = np.mod(np.asarray(theta, dtype=np.float64), self.theta_period)
        depth = wrapped * self.metres_per_radian
        # mod can return the period itself for tiny negative inputs.
        return np.where(depth >= self.depth_range_m, 0.0, depth)


def _fit_period(nu: np.ndarray, n: np.ndarray, step: int) -> tuple[float, float, float]:
    """``(P, alias_phase, alias_mismatch)``: the least-squares period of the model.

    Fits ``P nu_n ~ 2 pi n / g + c``; exact (no rounding) when ``nu == n``.
    """
    nominal = 2.0 * math.pi / step
    n_min = int(n.min())
    if np.array_equal(nu, n):
        return nominal, _wrap_phase(nominal * n_min), 0.0
    target = nominal * (n - n_min).astype(np.float64)
    x = nu - nu.mean()
    period = float(np.dot(x, target - target.mean()) / np.dot(x, x))
    c = float(np.mean(target - period * nu))
    mismatch = float(np.max(np.abs(period * nu + c - target)))
    # exp(1j (theta - P) nu_n) = exp(1j theta nu_n) exp(-1j P nu_n), and
    # P nu_n ~ 2 pi (n - n_min) / g - c: the amplitude takes exp(-1j c).
    return period, _wrap_phase(-c), mismatch


def _wrap_phase(x: float) -> float:
    return float(math.remainder(x, 2.0 * math.pi))


def _positive_float(name: str, value: float) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise SolverError(f"{name} must be a number > 0, got {value!r}") from None
    if not (math.isfinite(out) and out > 0.0):
        raise SolverError(f"{name} must be a finite number > 0, got {value!r}")
    return out
