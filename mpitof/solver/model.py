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
from dataclasses import dataclass

import numpy as np

from mpitof.solver.grid import FrequencyGrid
from mpitof.solver.smallsolve import cho_solve, cholesky

#: Target truncation error of the PLL-error Taylor series.
_TAYLOR_TOL = 1e-13
#: Beyond this Taylor order the model uses direct exponentials instead.
_MAX_TAYLOR_ORDER = 12
#: Length of the low power table (the outer-product trick).
_LOW = 8
#: Points per Rayleigh width of the Gram tables.
_GRAM_TABLE_DENSITY = 32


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
        self._gram_table: tuple[float, float, np.ndarray, np.ndarray] | None = None
        self._table_lock = threading.Lock()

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
        low = cholesky(gram[0])
        a = cho_solve(low, b)
        fitted = np.einsum("ka,ka->a", np.conj(b), a).real
        residual = block.energy - fitted
        return Evaluation(theta=theta, a=a, residual=residual, b=b, t1=t1, gram=gram, low=low)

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

        They depend on the phase difference only, so they come from a table of the
        moments ``M_s(x) = sum nu^s exp(-1j nu x)`` on a fine grid of x and a Taylor
        series around the nearest node, ``S_p(x + e) = sum_r (-1j e)^r / r! M_{p+r}(x)``,
        truncated where it is exact to ~1e-14.

        Parameters
        ----------
        diff : (pairs, A) float64 ndarray
            ``theta_i - theta_j``.

        Returns
        -------
        s : (3, pairs, A) complex128 ndarray
        """
        start, spacing, moments, inv_fact = self._table()
        pos = (diff - start) / spacing
        node = np.rint(pos)
        last = moments.shape[1] - 1
        if np.any(~np.isfinite(node)) or node.min() < 0 or node.max() > last:
            return self._gram_pairs_direct(diff, None, self.order_for(diff))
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

    def _table(self) -> tuple[float, float, np.ndarray, np.ndarray]:
        """The moment table of :meth:`gram_pairs`, built on first use."""
        table = self._gram_table
        if table is not None:
            return table
        with self._table_lock:
            if self._gram_table is not None:
                return self._gram_table
            g = self.grid
            spacing = g.theta_period / (g.span * _GRAM_TABLE_DENSITY)
            reach = 2.0 * g.theta_period
            nodes = np.arange(-reach, reach + spacing, spacing)
            nu = g.nu
            half = 0.5 * spacing * float(np.max(np.abs(nu)))
            terms = 1
            term = 1.0
            while term * math.exp(half) > _TAYLOR_TOL and terms < 40:
                term *= half / terms
                terms += 1
            weight = self.w2[g.positions]
            powers = weight[None, :] * nu[None, :] ** np.arange(terms + 2)[:, None]
            moments = np.empty((terms + 2, nodes.size), dtype=np.complex128)
            chunk = 4096
            for s0 in range(0, nodes.size, chunk):
                x = np.multiply.outer(nu, nodes[s0 : s0 + chunk])
                e = np.cos(x) - 1j * np.sin(x)
                moments[:, s0 : s0 + chunk] = powers @ e
            inv_fact = np.array([1.0 / math.factorial(r) for r in range(terms)])
            self._gram_table = (float(nodes[0]), float(spacing), moments, inv_fact)
            return self._gram_table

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


@dataclass(frozen=True, eq=False)
class Block:
    """A batch of pixels on the grid places of a :class:`SweepModel`.

    Attributes
    ----------
    z : (width, A) complex128 ndarray
        Phasors, zero at places without a frequency and at excluded samples.
    weight : (width, A) float64 ndarray or None
        1 where a sample is used, 0 elsewhere; None when every pixel uses every
        frequency of the grid.
    energy : (A,) float64 ndarray
        ``sum w2 |z|^2`` (the weighted energy).
    count : (A,) int64 ndarray
        Samples used per pixel.
    diag : (3, A) float64 ndarray
        ``sum w2 nu^p`` over the samples used, p = 0, 1, 2 (Gram diagonals).
    """

    z: np.ndarray
    weight: np.ndarray | None
    energy: np.ndarray
    count: np.ndarray
    diag: np.ndarray

    @classmethod
    def build(cls, model: SweepModel, z: np.ndarray, keep: np.ndarray | None) -> Block:
        """Place (A, F) phasors on the grid.

        Parameters
        ----------
        model : SweepModel
        z : (A, F) complex ndarray
            Finite phasors in the grid's frequency order.
        keep : (A, F) bool ndarray or None
            Samples to use (None: all).
        """
        n_px = z.shape[0]
        out = np.zeros((model.width, n_px), dtype=np.complex128)
        pos = model.grid.positions
        if keep is None:
            zu = z
            out[pos] = z.T
            weight = None
            diag = np.repeat((model.nu_powers @ model.present)[:, None], n_px, axis=1)
            count = np.full(n_px, model.grid.size, dtype=np.int64)
        else:
            zu = np.where(keep, z, 0.0)
            out[pos] = zu.T
            weight = np.zeros((model.width, n_px))
            weight[pos] = keep.T
            diag = model.nu_powers @ weight
            count = keep.sum(axis=1).astype(np.int64)
        w = model.w2[pos]
        energy = np.einsum("af,af,f->a", zu.real, zu.real, w) + np.einsum(
            "af,af,f->a", zu.imag, zu.imag, w
        )
        return cls(z=out, weight=weight, energy=energy, count=count, diag=diag)

    def take(self, index: np.ndarray) -> Block:
        """The sub-block of pixels ``index`` (integer or boolean)."""
        return Block(
            z=self.z[:, index],
            weight=None if self.weight is None else self.weight[:, index],
            energy=self.energy[index],
            count=self.count[index],
            diag=self.diag[:, index],
        )

    @property
    def size(self) -> int:
        """Number of pixels A."""
        return int(self.energy.size)


@dataclass(frozen=True, eq=False)
class Evaluation:
    """The model at one ``theta`` for a block of A pixels and K components.

    Attributes
    ----------
    theta : (K, A) float64 ndarray
    a : (K, A) complex128 ndarray
        Least-squares amplitudes.
    residual : (A,) float64 ndarray
        ``||z - E a||^2`` (as ``||z||^2 - b^H a``; may sit a rounding error below 0).
    b : (K, A) complex128 ndarray
        ``E^H z``.
    t1 : (K, A) complex128 ndarray
        ``(nu E)^H z``.
    gram : (3, K, K, A) complex128 ndarray
        ``sum nu^p conj(e_i) e_j`` for p = 0, 1, 2.
    low : (K, K, A) complex128 ndarray
        Cholesky factor of ``gram[0]``.
    """

    theta: np.ndarray
    a: np.ndarray
    residual: np.ndarray
    b: np.ndarray
    t1: np.ndarray
    gram: np.ndarray
    low: np.ndarray

    def take(self, keep: np.ndarray) -> Evaluation:
        """The evaluation restricted to pixels ``keep``."""
        return Evaluation(
            theta=self.theta[:, keep],
            a=self.a[:, keep],
            residual=self.residual[keep],
            b=self.b[:, keep],
            t1=self.t1[:, keep],
            gram=self.gram[..., keep],
            low=self.low[..., keep],
        )

    def where(self, mask: np.ndarray, other: Evaluation) -> Evaluation:
        """Pixel by pixel: this evaluation where ``mask``, else ``other``."""

        def pick(x: np.ndarray, y: np.ndarray) -> np.ndarray:
            return np.where(mask, x, y)

        return Evaluation(
            theta=pick(self.theta, other.theta),
            a=pick(self.a, other.a),
            residual=pick(self.residual, other.residual),
            b=pick(self.b, other.b),
            t1=pick(self.t1, other.t1),
            gram=pick(self.gram, other.gram),
            low=pick(self.low, other.low),
        )


def _horner(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``sum_q y[q] * x**q`` for y of shape (Q+1, ...) and x broadcastable to y[0]."""
    out = y[-1].copy()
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
