"""The K-path model of a sweep, evaluated for thousands of pixels at once.

A pixel's phasors follow ``z_n = sum_k a_k exp(1j * theta_k * nu_n)`` with
``nu_n = f_n / f0`` (the actual frequencies) and ``theta_k = 4 pi f0 d_k / c``.
:class:`SweepModel` evaluates everything a variable-projection fit needs, for a
stack of pixels and components, without a complex exponential per sample:

* ``exp(-1j theta n)`` on the nominal integer grid comes from two small tables of
  powers and one outer product (:meth:`SweepModel.conj_basis`);
* the PLL error ``delta_n = nu_n - n`` (|delta| < 0.005) enters exactly through a
  Taylor series ``exp(-1j theta delta) = sum_q (-1j theta)^q delta^q / q!`` whose
  real ``delta^q / q!`` are folded into the weights of one real matrix product per
  evaluation (on the float view of the complex data: half the work of a complex
  product); the order is picked per call so that the series is exact to ~1e-13.
  If the grid is far off (large ``theta delta``) the model uses direct exponentials.

Arrays are *pixel-last* (samples, components, pixels), so every vectorised step
runs along long contiguous rows.  Samples live on the grid places
``m = 0 .. width - 1`` (``width`` is ``span`` rounded up to a multiple of 8);
places without a frequency carry zero weight.
"""

from __future__ import annotations

import math
import threading

import numpy as np
from numpy.typing import NDArray

from mpitof.solver.batch import Block, Evaluation
from mpitof.solver.gram import GramTable
from mpitof.solver.grid import FrequencyGrid
from mpitof.solver.smallsolve import cho_solve, cholesky

# Block and Evaluation live in mpitof.solver.batch; they are re-exported here.
__all__ = ["Block", "Evaluation", "SweepModel"]

#: Target truncation error of the PLL-error Taylor series.
_TAYLOR_TOL = 1e-13
#: Beyond this Taylor order the model uses direct exponentials instead.
_MAX_TAYLOR_ORDER = 12
#: Length of the low power table (the outer-product trick).
_LOW = 8


class SweepModel:
    """Evaluation engine of the multi-path model for one frequency grid.

    Parameters
    ----------
    grid : FrequencyGrid
        The sweep's frequencies.
    weights : (F,) array_like of float, optional
        Least-squares weight of each frequency (> 0), in the grid's frequency
        order; default 1.  With a calibration ``h(f)`` the solver fits ``z / h``
        with weights ``|h|^2``, which keeps the noise white.
    exact : bool, optional
        Force direct exponentials instead of the power tables (slower; used to
        check the fast path).

    Attributes
    ----------
    grid : FrequencyGrid
    width : int
        Number of grid places the per-pixel arrays hold (>= ``grid.span``).
    max_order : int
        Largest Taylor order of the PLL-error series (0 on an exact grid or in
        exact mode).
    exact : bool
        True if the model uses direct exponentials.
    present : (width,) float64 ndarray
        1 at places that carry a frequency.
    w2 : (width,) float64 ndarray
        The least-squares weight at those places, 0 elsewhere.
    weighted : bool
        True if some weight differs from 1.
    nu : (width,) float64 ndarray
        ``f / f0`` at those places, 0 elsewhere.
    """

    def __init__(
        self, grid: FrequencyGrid, *, weights: np.ndarray | None = None, exact: bool = False
    ) -> None:
        self.grid = grid
        self.width = _LOW * math.ceil(grid.span / _LOW)
        pos = grid.positions
        present = np.zeros(self.width)
        present[pos] = 1.0
        nu = np.zeros(self.width)
        nu[pos] = grid.nu
        delta = np.zeros(self.width)
        delta[pos] = grid.nu - grid.index
        self.present = present
        self.nu = nu
        w2 = np.zeros(self.width)
        w2[pos] = 1.0 if weights is None else np.asarray(weights, dtype=np.float64)
        self.w2 = w2
        self.weighted = bool(np.any(w2[pos] != 1.0))
        self._max_delta = float(np.max(np.abs(delta)))
        # theta stays within two periods of 0 in every fit.
        order = _taylor_order(2.0 * grid.theta_period * self._max_delta)
        self.exact = bool(exact or order > _MAX_TAYLOR_ORDER)
        self.max_order = 0 if self.exact else order
        self._data_weights: list[np.ndarray] = []
        self._pair_weights: list[np.ndarray] = []
        for q1 in range(1, self.max_order + 2):
            q = np.arange(q1)
            if self.exact:
                series = np.ones((q1, self.width))
            else:
                fact = np.array([math.factorial(int(i)) for i in q], dtype=np.float64)
                series = delta[None, :] ** q[:, None] / fact[:, None]
            series = series * w2[None, :]
            nu_pow = [series * (nu[None, :] ** p) for p in range(3)]
            #: (2 q1, width): rows of sum z conj(e) and sum nu z conj(e).
            self._data_weights.append(np.ascontiguousarray(np.concatenate(nu_pow[:2])))
            #: (3 q1, width): rows of the Gram sums for nu^0, nu^1, nu^2.
            self._pair_weights.append(np.ascontiguousarray(np.concatenate(nu_pow)))
        #: (3, width) powers nu^0, nu^1, nu^2 at present places (Gram diagonals).
        self.nu_powers = w2[None, :] * nu[None, :] ** np.arange(3)[:, None]
        self._local = threading.local()
        self._gram = GramTable(grid, self.w2[pos])

    def _scratch(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """A reusable complex buffer of ``shape``, private to the calling thread.

        The large temporaries of :meth:`evaluate` live here: allocating them afresh
        on every call costs more in page faults than the arithmetic itself.
        """
        store = getattr(self._local, "store", None)
        if store is None:
            store = self._local.store = {}
        size = math.prod(shape)
        buf = store.get(name)
        if buf is None or buf.size < size:
            buf = store[name] = np.empty(max(size, 1), dtype=np.complex128)
        return buf[:size].reshape(shape)

    def order_for(self, theta: np.ndarray) -> int:
        """Taylor order that makes the PLL-error series exact for these phases."""
        if self.exact or self._max_delta == 0.0 or theta.size == 0:
            return 0
        bound = float(np.max(np.abs(theta))) * self._max_delta
        return min(_taylor_order(bound), self.max_order)

    # -- the basis ------------------------------------------------------------------

    def conj_basis(self, theta: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """``exp(-1j * theta * n)`` (or ``* nu`` in exact mode) on the grid places.

        Parameters
        ----------
        theta : (...) float64 ndarray
        out : (width, ...) complex128 ndarray, optional
            C-contiguous buffer to fill.

        Returns
        -------
        basis : (width, ...) complex128 ndarray
            On the nominal indices ``n = first_index + step * m``; the PLL error is
            applied by the Taylor weights.
        """
        shape = theta.shape
        flat = theta.reshape(-1)
        if out is None:
            out = np.empty((self.width,) + shape, dtype=np.complex128)
        if self.exact:
            x = np.multiply.outer(self.nu, flat)
            res = out.reshape(x.shape)
            np.cos(x, out=res.real)
            np.sin(x, out=res.imag)
            np.negative(res.imag, out=res.imag)
            return out
        g = self.grid
        step = np.exp(-1j * g.step * flat)
        low = np.empty((_LOW, flat.size), dtype=np.complex128)
        low[0] = np.exp(-1j * g.first_index * flat)
        for r in range(1, _LOW):
            np.multiply(low[r - 1], step, out=low[r])
        n_high = self.width // _LOW
        res = out.reshape(n_high, _LOW, flat.size)
        res[0] = low
        if n_high > 1:
            high = np.exp(-1j * (_LOW * g.step) * flat)
            hq = high.copy()
            for q in range(1, n_high):
                np.multiply(low, hq[None, :], out=res[q])
                if q + 1 < n_high:
                    hq *= high
        return out

    def basis(self, theta: np.ndarray) -> np.ndarray:
        """Exact model columns ``exp(1j * theta * nu)`` at the present places.

        Parameters
        ----------
        theta : (...) float64 ndarray

        Returns
        -------
        e : (width, ...) complex128 ndarray
            Zero at places without a frequency.
        """
        x = np.multiply.outer(self.nu, theta)
        out = np.empty(x.shape, dtype=np.complex128)
        np.cos(x, out=out.real)
        np.sin(x, out=out.imag)
        out *= self.present.reshape((-1,) + (1,) * theta.ndim)
        return out

    # -- the fit quantities -----------------------------------------------------------

    def evaluate(self, block: Block, theta: np.ndarray) -> Evaluation:
        """Everything the variable-projection fit needs at ``theta``.

        Parameters
        ----------
        block : Block
            The pixels (A of them).
        theta : (K, A) float64 ndarray
            Phases per unit index of the K components.

        Returns
        -------
        Evaluation
            Least-squares amplitudes, residual energy and the Gram sums.
        """
        b, t1, gram = self.products(block, theta)
        low = cholesky(gram[0])
        a = cho_solve(low, b)
        fitted = np.einsum("ka,ka->a", np.conj(b), a).real
        residual = block.energy - fitted
        return Evaluation(theta=theta, a=a, residual=residual, b=b, t1=t1, gram=gram, low=low)

    def products(self, block: Block, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The data and Gram sums of the model columns at ``theta``.

        Returns
        -------
        b, t1 : (K, A) complex128 ndarray
            ``E^H z`` and ``(nu E)^H z`` (weighted).
        gram : (3, K, K, A) complex128 ndarray
            ``sum w2 nu^p conj(e_i) e_j`` for p = 0, 1, 2.
        """
        k, count = theta.shape
        width = self.width
        if k > 1:
            ii, jj = np.triu_indices(k, 1)
            diff = theta[ii] - theta[jj]  # (pairs, A)
            order = max(self.order_for(theta), self.order_for(diff))
        else:
            order = self.order_for(theta)
        q1 = order + 1
        ec = self.conj_basis(theta, self._scratch("data", (width, k, count)))
        ec *= block.z[:, None, :]
        flat = ec.reshape(width, k * count).view(np.float64)
        y = (self._data_weights[order] @ flat).view(np.complex128).reshape(2 * q1, k, count)
        step = -1j * theta
        b = _horner(y[:q1], step)
        t1 = _horner(y[q1:], step)
        gram = np.empty((3, k, k, count), dtype=np.complex128)
        for i in range(k):
            gram[:, i, i, :] = block.diag
        if k > 1:
            if block.weight is None and not self.exact:
                pairs = self.gram_pairs(diff)
            else:
                pairs = self._gram_pairs_direct(diff, block.weight, order)
            for p in range(3):
                gram[p, ii, jj] = pairs[p]
                gram[p, jj, ii] = np.conj(pairs[p])
        return b, t1, gram

    def _gram_pairs_direct(
        self, diff: np.ndarray, weight: np.ndarray | None, order: int
    ) -> np.ndarray:
        """Gram sums of component pairs by direct summation over the samples.

        Parameters
        ----------
        diff : (pairs, A) float64 ndarray
            ``theta_i - theta_j``.
        weight : (width, A) float64 ndarray or None
            Per-pixel sample weights.
        order : int
            Taylor order of the PLL-error series.

        Returns
        -------
        s : (3, pairs, A) complex128 ndarray
            ``sum w nu^p exp(-1j nu diff)`` for p = 0, 1, 2.
        """
        n_pairs, count = diff.shape
        q1 = order + 1
        pc = self.conj_basis(diff, self._scratch("pairs", (self.width, n_pairs, count)))
        if weight is not None:
            pc *= weight[:, None, :]
        flat = pc.reshape(self.width, -1).view(np.float64)
        yp = (self._pair_weights[order] @ flat).view(np.complex128).reshape(3, q1, n_pairs, count)
        step = -1j * diff
        return np.stack([_horner(yp[p], step) for p in range(3)])

    def gram_pairs(self, diff: np.ndarray) -> np.ndarray:
        """Gram sums ``sum nu^p exp(-1j nu diff)`` of pixels that use every sample.

        They depend on the phase difference only, so they come from the moment
        table (:class:`~mpitof.solver.gram.GramTable`); a difference outside the
        table is summed directly.

        Parameters
        ----------
        diff : (pairs, A) float64 ndarray
            ``theta_i - theta_j``.

        Returns
        -------
        s : (3, pairs, A) complex128 ndarray
        """
        s = self._gram.pairs(diff)
        if s is None:
            return self._gram_pairs_direct(diff, None, self.order_for(diff))
        return s

    def normal_equations(self, ev: Evaluation) -> tuple[np.ndarray, np.ndarray]:
        """Gauss-Newton system of the variable-projection fit in ``theta``.

        Returns
        -------
        hessian : (K, K, A) float64 ndarray
            ``Re(D^H (I - P) D)`` with ``D_k = 1j nu e_k a_k`` and ``P`` the projector
            on the model columns (Kaufman's approximation, which is also the
            Schur complement of the Fisher information in ``theta``, times
            ``sigma^2 / 2``).
        gradient : (K, A) float64 ndarray
            ``Re(D^H r)``: the Gauss-Newton step solves ``hessian @ step = gradient``.
        """
        g1 = ev.gram[1]
        g2 = ev.gram[2]
        ginv_g1 = cho_solve(ev.low, g1)
        m = g2 - np.einsum("ila,lja->ija", g1, ginv_g1)
        a = ev.a
        hessian = (np.conj(a)[:, None, :] * a[None, :, :] * m).real
        s1a = np.einsum("kla,la->ka", g1, a)
        gradient = (-1j * np.conj(a) * (ev.t1 - s1a)).real
        return hessian, gradient

    def nominal_residual(self, block: Block, theta: np.ndarray, a: np.ndarray) -> np.ndarray:
        """``z - E a`` on the nominal grid (PLL errors ignored: only the FFT uses it).

        Parameters
        ----------
        block : Block
        theta : (K, A) float64 ndarray
        a : (K, A) complex128 ndarray

        Returns
        -------
        r : (width, A) complex128 ndarray
        """
        if theta.shape[0] == 0:
            return block.z
        ec = self.conj_basis(theta)  # (W, k, A)
        fit = np.conj(np.einsum("wka,ka->wa", ec, np.conj(a)))
        fit *= self.present[:, None] if block.weight is None else block.weight
        resid: NDArray[np.complex128] = block.z - fit
        return resid

    def residual_vectors(self, block: Block, theta: np.ndarray, a: np.ndarray) -> np.ndarray:
        """``z - E a`` on the grid places, with the exact model.

        Parameters
        ----------
        block : Block
        theta : (K, A) float64 ndarray
        a : (K, A) complex128 ndarray

        Returns
        -------
        r : (width, A) complex128 ndarray
            Zero at unused samples.
        """
        r = block.z.copy()
        if theta.shape[0]:
            r -= np.einsum("wka,ka->wa", self.basis(theta), a)
        r *= self.present[:, None] if block.weight is None else block.weight
        return r


def _horner(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``sum_q y[q] * x**q`` for y of shape (Q+1, ...) and x broadcastable to y[0]."""
    out: NDArray[np.complex128] = y[-1].copy()
    for q in range(y.shape[0] - 2, -1, -1):
        out *= x
        out += y[q]
    return out


def _taylor_order(bound: float) -> int:
    """Smallest q with ``bound^(q+1) / (q+1)! * e^bound <= _TAYLOR_TOL``."""
    if bound == 0.0:
        return 0
    term = 1.0
    for q in range(0, 64):
        term *= bound / (q + 1)
        if term * math.exp(bound) <= _TAYLOR_TOL:
            return q
    return 64
