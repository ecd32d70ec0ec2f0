"""The Gram-moment table: pair sums of the model columns from a precomputed table.

For pixels that use every sample, the Gram sum of two model columns depends on
their phase difference ``x`` only.  :class:`GramTable` holds the moments
``M_s(x) = sum w2 nu^s exp(-1j nu x)`` on a fine grid of ``x`` (built on first use,
once, under a lock) and evaluates the sums near any node by a Taylor series.
:class:`mpitof.solver.model.SweepModel` owns one table per sweep model.
"""

from __future__ import annotations

import math
import threading

import numpy as np
from numpy.typing import NDArray

from mpitof.solver.grid import FrequencyGrid

#: Target truncation error of the moment Taylor series.
TAYLOR_TOL = 1e-13
#: Points per Rayleigh width of the table.
GRAM_TABLE_DENSITY = 32

_Table = tuple[float, float, NDArray[np.complex128], NDArray[np.float64]]


class GramTable:
    """Moments of the weighted model columns on a fine grid of phase differences.

    Parameters
    ----------
    grid : FrequencyGrid
        The sweep's frequencies.
    weight : (F,) float64 ndarray
        Least-squares weight of each frequency, in the grid's frequency order.
    """

    def __init__(self, grid: FrequencyGrid, weight: NDArray[np.float64]) -> None:
        self.grid = grid
        self.weight = weight
        self._table: _Table | None = None
        self._lock = threading.Lock()

    def pairs(self, diff: NDArray[np.float64]) -> NDArray[np.complex128] | None:
        """Gram sums ``sum w2 nu^p exp(-1j nu diff)``, p = 0, 1, 2, from the table.

        The sums come from the nearest node ``x`` by the series
        ``S_p(x + e) = sum_r (-1j e)^r / r! M_{p+r}(x)``, truncated where it is
        exact to ~1e-14.

        Parameters
        ----------
        diff : (pairs, A) float64 ndarray
            ``theta_i - theta_j``.

        Returns
        -------
        s : (3, pairs, A) complex128 ndarray or None
            None if some difference is not finite or lies outside the table
            (beyond two periods): the caller sums directly.
        """
        start, spacing, moments, inv_fact = self._build()
        pos = (diff - start) / spacing
        node = np.rint(pos)
        last = moments.shape[1] - 1
        # initial=: a chunk with no pixel left (all stopped) is a valid, empty call.
        if np.any(~np.isfinite(node)) or node.min(initial=0) < 0 or node.max(initial=0) > last:
            return None
        eps = (pos - node) * spacing
        idx = node.astype(np.intp)
        terms = inv_fact.size
        gathered = moments[:, idx]  # (terms + 2, pairs, A)
        power = np.empty((terms,) + diff.shape, dtype=np.complex128)
        power[0] = 1.0
        step = -1j * eps
        for r in range(1, terms):
            np.multiply(power[r - 1], step, out=power[r])
        power *= inv_fact.reshape((-1,) + (1,) * diff.ndim)
        return np.stack(
            [np.einsum("r...,r...->...", power, gathered[p : p + terms]) for p in range(3)]
        )

    def _build(self) -> _Table:
        """The table ``(start, spacing, moments, 1 / r!)``, built on first use."""
        table = self._table
        if table is not None:
            return table
        with self._lock:
            if self._table is not None:
                return self._table
            g = self.grid
            spacing = g.theta_period / (g.span * GRAM_TABLE_DENSITY)
            reach = 2.0 * g.theta_period
            nodes = np.arange(-reach, reach + spacing, spacing)
            nu = g.nu
            half = 0.5 * spacing * float(np.max(np.abs(nu)))
            terms = 1
            term = 1.0
            while term * math.exp(half) > TAYLOR_TOL and terms < 40:
                term *= half / terms
                terms += 1
            powers = self.weight[None, :] * nu[None, :] ** np.arange(terms + 2)[:, None]
            moments = np.empty((terms + 2, nodes.size), dtype=np.complex128)
            chunk = 4096
            for s0 in range(0, nodes.size, chunk):
                x = np.multiply.outer(nu, nodes[s0 : s0 + chunk])
                e = np.cos(x) - 1j * np.sin(x)
                moments[:, s0 : s0 + chunk] = powers @ e
            inv_fact = np.array([1.0 / math.factorial(r) for r in range(terms)])
            self._table = (float(nodes[0]), float(spacing), moments, inv_fact)
            return self._table
