"""Harmonics of the correlation waveform, as the solver's atoms see them.

A board with square drive and reference has a triangle-like correlation whose odd
harmonics ``m`` its N-bucket sampling folds into the fundamental's bin: an order
``m = 1 (mod N)`` arrives as ``exp(+j m psi)`` and ``m = -1 (mod N)`` as
``exp(-j m psi)`` (``mpitof.emulator.waveform``, Notes).  After calibration a
path at depth ``d`` therefore shows, at frequency ``f`` with ``w = 4 pi f / c``,

.. math::

    a \\Bigl[e^{j w d} + \\sum_i b_i(f)\\, e^{j s_i w d}\\Bigr],

with the *signed orders* ``s_i`` (e.g. ``-3, +5, -7, +9`` for N = 4) and complex
coefficients ``b_i(f)`` relative to the fundamental.  :class:`Harmonics` holds
them for one frequency list; a calibration measures them (``mpitof calibrate``)
and :func:`mpitof.solver.decompose` takes them as ``harmonics=``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mpitof.errors import SolverError

__all__ = ["Harmonics", "signed_orders"]

#: A harmonic order is kept when ``max_f |b_i(f)|`` reaches this (smaller ones
#: are below every noise level the solver meets; see :meth:`Harmonics.significant`).
NEGLIGIBLE_COEFFICIENT = 1e-6


def signed_orders(max_harmonic: int, n_buckets: int = 4) -> np.ndarray:
    """The orders that N-bucket sampling folds onto the fundamental, signed.

    Parameters
    ----------
    max_harmonic : int
        Highest odd harmonic considered, >= 1.
    n_buckets : int, optional
        Buckets per period, >= 3 (default 4).

    Returns
    -------
    orders : (M,) int64 ndarray
        ``+m`` for odd ``m = 1 (mod N)`` and ``-m`` for odd ``m = -1 (mod N)``,
        ``3 <= m <= max_harmonic``, sorted by ``m`` (the fundamental is not listed).

    Raises
    ------
    SolverError
        If an argument is not an integer in its range.
    """
    for name, value, low in (("max_harmonic", max_harmonic, 1), ("n_buckets", n_buckets, 3)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise SolverError(f"{name} must be an integer >= {low}, got {value!r}")
    out = []
    for m in range(3, int(max_harmonic) + 1, 2):
        if m % n_buckets == 1:
            out.append(m)
        elif m % n_buckets == n_buckets - 1:
            out.append(-m)
    return np.array(out, dtype=np.int64)


@dataclasses.dataclass(frozen=True)
class Harmonics:
    """Folded harmonic orders and their coefficients at each frequency.

    Attributes
    ----------
    orders : (M,) int64 ndarray
        Signed orders ``s_i`` (module docstring), distinct, none of them 0 or 1.
    coefficients : (F, M) complex128 ndarray
        ``b_i(f)`` relative to the fundamental, in the order of the sweep's
        frequencies, finite.
    """

    orders: np.ndarray
    coefficients: np.ndarray

    def __post_init__(self) -> None:
        orders = np.asarray(self.orders)
        coefficients = np.asarray(self.coefficients)
        if orders.ndim != 1 or not np.issubdtype(orders.dtype, np.integer):
            raise SolverError(f"harmonic orders must be a 1-D integer array, got {orders!r}")
        if np.any((orders == 0) | (orders == 1)):
            raise SolverError("harmonic orders must not include 0 or the fundamental (1)")
        if np.unique(orders).size != orders.size:
            raise SolverError(f"harmonic orders must be distinct, got {orders.tolist()}")
        if coefficients.ndim != 2 or coefficients.shape[1] != orders.size:
            raise SolverError(
                f"harmonic coefficients must have shape (F, {orders.size}), got {coefficients.shape}"
            )
        if not np.all(np.isfinite(coefficients)):
            raise SolverError("harmonic coefficients must be finite")
        object.__setattr__(self, "orders", orders.astype(np.int64))
        object.__setattr__(self, "coefficients", coefficients.astype(np.complex128))

    @property
    def frequency_count(self) -> int:
        """F, the number of frequencies the coefficients cover."""
        return int(self.coefficients.shape[0])

    @classmethod
    def from_waveform_coefficients(
        cls, coefficients: np.ndarray, orders_m: np.ndarray, n_buckets: int = 4
    ) -> Harmonics:
        """Fold a correlation's harmonic coefficients into the solver's signed orders.

        Parameters
        ----------
        coefficients : (F, M) array_like of complex
            ``c_m(f)`` of the correlation, relative to the fundamental, one column
            per order of ``orders_m`` (e.g. ``CorrelationWaveform.coefficients``).
        orders_m : (M,) array_like of int
            The harmonic orders ``m >= 1`` of the columns (odd; 1 is the
            fundamental and is skipped).
        n_buckets : int, optional
            Buckets per period N, >= 3 (default 4).

        Returns
        -------
        Harmonics
            Order ``+m`` with ``b = c_m`` for ``m = 1 (mod N)`` and order ``-m``
            with ``b = conj(c_m)`` for ``m = -1 (mod N)`` (the N-bucket DFT,
            ``mpitof.emulator.waveform`` Notes); other orders do not reach the
            fundamental's bin and are dropped.

        Raises
        ------
        SolverError
            If the shapes disagree, an order is not an integer >= 1, or
            ``n_buckets`` is not an integer >= 3.
        """
        c = np.asarray(coefficients, dtype=np.complex128)
        m = np.asarray(orders_m)
        if m.ndim != 1 or not np.issubdtype(m.dtype, np.integer) or np.any(m < 1):
            raise SolverError(f"orders_m must be a 1-D array of integers >= 1, got {orders_m!r}")
        if c.ndim != 2 or c.shape[1] != m.size:
            raise SolverError(f"coefficients must have shape (F, {m.size}), got {c.shape}")
        signed_orders(1, n_buckets)  # checks n_buckets
        orders, columns = [], []
        for i, order in enumerate(int(v) for v in m):
            if order == 1:
                continue
            if order % n_buckets == 1:
                orders.append(order)
                columns.append(c[:, i])
            elif order % n_buckets == n_buckets - 1:
                orders.append(-order)
                columns.append(np.conj(c[:, i]))
        coef = np.stack(columns, axis=1) if columns else np.zeros((c.shape[0], 0), np.complex128)
        return cls(np.array(orders, dtype=np.int64), coef)

    def significant(self, threshold: float = NEGLIGIBLE_COEFFICIENT) -> Harmonics:
        """The orders whose largest ``|b_i(f)|`` reaches ``threshold`` (the others
        cost work and change no fit)."""
        keep = np.max(np.abs(self.coefficients), axis=0, initial=0.0) >= threshold
        return Harmonics(self.orders[keep], self.coefficients[:, keep])
