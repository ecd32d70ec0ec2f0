"""The sweep model with calibrated atoms: harmonic ghosts, real non-negative amplitudes.

:class:`AtomModel` is a :class:`~mpitof.solver.model.SweepModel` whose columns are

.. math::

    e(\\theta)_n = e^{j \\theta \\nu_n} + \\sum_i b_i(f_n)\\, e^{j s_i \\theta \\nu_n},

the fundamental plus the harmonic orders that N-bucket sampling folds onto it
(:class:`~mpitof.solver.harmonics.Harmonics`; none: the plain fundamental), and
whose amplitudes are complex (``"complex"``) or real and non-negative
(``"physical"``: calibrated data, the phase at zero frequency is known).

The variable-projection fit needs, at ``theta``, the products of the columns
``E`` and of their derivatives ``F = dE / dtheta`` with the data and with each
other.  The :class:`~mpitof.solver.batch.Evaluation` of this model holds them in
the general form (``t1 = F^H z``, ``gram = (E^H E, E^H F, F^H F)``), which only
this model's :meth:`AtomModel.normal_equations` reads; ``gram[0]`` is ``E^H E``
as for the plain model.  Without harmonics the sums come from the plain model's
fast tables (``F = j nu E``); with them the columns are built explicitly, the
harmonics as powers of the fundamental's exact exponential.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from mpitof.solver.batch import Block, Evaluation
from mpitof.solver.grid import FrequencyGrid
from mpitof.solver.harmonics import Harmonics
from mpitof.solver.model import SweepModel
from mpitof.solver.nnls import nnls
from mpitof.solver.smallsolve import cho_solve, cholesky

#: Pixels per sub-chunk of the explicit columns (their arrays stay in cache).
_SUB = 128
#: The amplitude models :func:`mpitof.solver.decompose` knows.
AMPLITUDES = ("complex", "physical")


class AtomModel(SweepModel):
    """A sweep model with harmonic atoms and/or physical amplitudes.

    Parameters
    ----------
    grid : FrequencyGrid
    weights : (F,) array_like of float, optional
        As for :class:`SweepModel`.
    harmonics : Harmonics, optional
        Orders and coefficients, in the grid's frequency order (F rows).
    physical : bool, optional
        Real non-negative amplitudes (default False: complex).
    """

    def __init__(
        self,
        grid: FrequencyGrid,
        *,
        weights: np.ndarray | None = None,
        harmonics: Harmonics | None = None,
        physical: bool = False,
    ) -> None:
        super().__init__(grid, weights=weights)
        self.physical = bool(physical)
        self.orders: NDArray[np.int64] = np.zeros(0, dtype=np.int64)
        #: (width, M) coefficients on the grid places, 0 elsewhere.
        self.beta: NDArray[np.complex128] = np.zeros((self.width, 0), dtype=np.complex128)
        if harmonics is not None and harmonics.orders.size:
            self.orders = harmonics.orders
            beta = np.zeros((self.width, self.orders.size), dtype=np.complex128)
            beta[grid.positions] = harmonics.coefficients
            self.beta = beta
        self._setup_harmonics()

    @property
    def harmonic(self) -> bool:
        """True if the columns carry harmonic orders."""
        return bool(self.orders.size)

    def _setup_harmonics(self) -> None:
        """The PLL-error series of the exact exponential, and the Horner tables
        and power plan of the harmonic orders, by sign."""
        grid = self.grid
        delta = np.zeros(self.width)
        delta[grid.positions] = grid.nu - grid.index
        q = np.arange(self.max_order + 1)
        fact = np.array([math.factorial(int(v)) for v in q], dtype=np.float64)
        taylor = delta[None, :] ** q[:, None] / fact[:, None]  # (q1, width)
        inter = np.zeros((q.size, 2 * self.width))
        inter[:, 0::2] = np.where(q % 2 == 0, (-1.0) ** (q // 2), 0.0)[:, None] * taylor
        inter[:, 1::2] = np.where(q % 2 == 1, (-1.0) ** (q // 2), 0.0)[:, None] * taylor
        inter *= np.repeat(self.present, 2)[None, :]  # zero columns where absent
        #: (q1, 2 width): rows of j^q delta^q / q!, real and imaginary interleaved.
        self._taylor_interleaved = inter
        self._families = []
        for sign in (1, -1):
            sel = np.flatnonzero(np.sign(self.orders) == sign)
            if sel.size == 0:
                continue
            order = sel[np.argsort(np.abs(self.orders[sel]))]
            m = np.abs(self.orders[order])
            # (2, M, width): the coefficients of E and of dE/dtheta / (j nu).
            beta = self.beta[:, order].T
            coef = np.stack([beta, self.orders[order][:, None] * beta])
            # A negative family sums conj(c conj(u)^m) = conj(conj(c) u^m): its
            # Horner runs in powers of u with conjugated coefficients.
            if sign < 0:
                coef = np.conj(coef)
            self._families.append((sign, m, np.ascontiguousarray(coef)))
        self._families32 = [
            (sg, m, np.ascontiguousarray(c.astype(np.complex64)[:, :, None, None, :]))
            for sg, m, c in self._families
        ]
        # Every power the Horner sums use, each as a product of two earlier ones.
        needed: set[int] = set()
        for _, m, _ in self._families:
            needed.add(int(m[0]))
            needed.update(int(v) for v in np.diff(m))
        self._power_plan: list[tuple[int, int, int]] = []
        have = {1}
        for target in sorted(needed):
            self._plan_power(target, have)

    def _plan_power(self, m: int, have: set[int]) -> None:
        """Add ``u^m`` to the power plan (by halving), after what it needs."""
        if m in have:
            return
        a = m // 2
        b = m - a
        self._plan_power(a, have)
        self._plan_power(b, have)
        self._power_plan.append((m, a, b))
        have.add(m)

    # -- the columns --------------------------------------------------------------

    def exact_exponential(self, theta: np.ndarray) -> np.ndarray:
        """``exp(1j theta nu)`` at every grid place, pixel-first.

        Parameters
        ----------
        theta : (K, A) float64 ndarray

        Returns
        -------
        u : (A, K, width) complex128 ndarray
            From the power tables on the nominal indices and the PLL error's
            Taylor series (one small matrix product); direct exponentials in
            exact mode.  Zero at places without a frequency (so the sums of an
            unweighted model need no weights).
        """
        tt = np.ascontiguousarray(theta.T)  # (A, K)
        if self.exact:
            x = tt[..., None] * self.nu
            out = np.empty(x.shape, dtype=np.complex128)
            np.cos(x, out=out.real)
            np.sin(x, out=out.imag)
            out *= self.present
            return out
        g = self.grid
        low_n = 8
        n_high = self.width // low_n
        # Two small power tables by recurrence (three exponentials per path) and
        # their outer product.
        low = np.empty(tt.shape + (low_n,), dtype=np.complex128)
        low[..., 0] = np.exp(1j * g.first_index * tt)
        ratio = np.exp(1j * g.step * tt)
        for r in range(1, low_n):
            np.multiply(low[..., r - 1], ratio, out=low[..., r])
        high = np.empty(tt.shape + (n_high,), dtype=np.complex128)
        high[..., 0] = 1.0
        if n_high > 1:
            big = np.exp(1j * (low_n * g.step) * tt)
            for q in range(1, n_high):
                np.multiply(high[..., q - 1], big, out=high[..., q])
        u = (high[..., :, None] * low[..., None, :]).reshape(tt.shape + (self.width,))
        if self._max_delta > 0.0:
            # exp(1j theta delta) = sum_q theta^q (j^q delta^q / q!): one real
            # product whose columns interleave the real and imaginary parts.
            q1 = self.order_for(theta) + 1
            thp = np.empty(tt.shape + (q1,))
            thp[..., 0] = 1.0
            for q in range(1, q1):
                np.multiply(thp[..., q - 1], tt, out=thp[..., q])
            flat = thp.reshape(-1, q1) @ self._taylor_interleaved[:q1]  # one product
            u *= flat.view(np.complex128).reshape(u.shape)
        elif not np.all(self.present):
            u *= self.present
        return u

    def atoms(
        self, theta: np.ndarray, derivative: bool = True, u: np.ndarray | None = None
    ) -> np.ndarray:
        """The exact columns ``E`` (and ``dE / dtheta``) at ``theta``, pixel-first.

        Parameters
        ----------
        theta : (K, A) float64 ndarray
        derivative : bool, optional
            Also the derivatives (default True).
        u : (A, K, width) complex128 ndarray, optional
            :meth:`exact_exponential` of ``theta``, if at hand.

        Returns
        -------
        x : (A, 2K, width) or (A, K, width) complex128 ndarray
            ``E`` in the first K rows of each pixel, ``dE / dtheta`` in the
            next K; zero at places without a frequency.
        """
        if u is None:
            u = self.exact_exponential(theta)  # (A, K, width)
        k = theta.shape[0]
        rows = 2 if derivative else 1
        out = np.empty((u.shape[0], rows * k, self.width), dtype=np.complex128)
        ghosts = self._ghosts(u, rows) if self.harmonic else None
        if ghosts is None:
            out[:, :k] = u
            if derivative:
                out[:, k:] = u
        else:
            np.add(u, ghosts[0], out=out[:, :k])
            if derivative:
                np.add(u, ghosts[1], out=out[:, k:])
        if derivative:
            out[:, k:] *= 1j * self.nu
        return out

    def _ghosts(self, u: np.ndarray, rows: int) -> np.ndarray:
        """``sum_i b_i u^{s_i}`` (row 0) and ``sum_i s_i b_i u^{s_i}`` (row 1).

        The ghosts are at most ~11 % of a path: they are summed in single
        precision (relative error ~1e-7 of a ghost, ~1e-8 of the path), which
        halves the memory traffic of the dominant cost.
        """
        powers = {1: u.astype(np.complex64)}
        for target, a, b in self._power_plan:
            powers[target] = powers[a] * powers[b]
        total = np.empty((rows,) + u.shape, dtype=np.complex64)
        spare = np.empty_like(total) if len(self._families32) > 1 else total
        for j, (sign, m, coef) in enumerate(self._families32):
            h = total if j == 0 else spare
            c = coef[:rows]  # (rows, M, 1, 1, width)
            # Horner in the gaps between the orders of one sign.
            if m.size > 1:
                np.multiply(c[:, -1], powers[int(m[-1] - m[-2])], out=h)
            else:
                h[:] = c[:, -1]
            for i in range(m.size - 2, -1, -1):
                np.add(h, c[:, i], out=h)
                if i > 0:
                    np.multiply(h, powers[int(m[i] - m[i - 1])], out=h)
            np.multiply(h, powers[int(m[0])], out=h)
            if sign < 0:
                np.conjugate(h, out=h)
            if j > 0:
                np.add(total, h, out=total)
        return total

    # -- the fit quantities -------------------------------------------------------

    def evaluate(self, block: Block, theta: np.ndarray) -> Evaluation:
        """As :meth:`SweepModel.evaluate`, with this model's columns and amplitudes."""
        if self.harmonic:
            b, t, gram = self._explicit_products(block, theta)
        else:
            b, t1, g = self.products(block, theta)
            t = -1j * t1
            gram = np.stack([g[0], 1j * g[1], g[2]])
        if self.physical:
            g_real = np.ascontiguousarray(gram[0].real)
            b_real = b.real
            low = cholesky(g_real).astype(np.complex128)
            x = nnls(g_real, b_real)
            quad = np.einsum("ka,kla,la->a", x, g_real, x)
            residual = block.energy - (2.0 * np.einsum("ka,ka->a", b_real, x) - quad)
            a = x.astype(np.complex128)
        else:
            low = cholesky(gram[0])
            a = cho_solve(low, b)
            residual = block.energy - np.einsum("ka,ka->a", np.conj(b), a).real
        return Evaluation(theta=theta, a=a, residual=residual, b=b, t1=t, gram=gram, low=low)

    def _explicit_products(
        self, block: Block, theta: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``E^H z``, ``F^H z`` and ``(E^H E, E^H F, F^H F)`` from the built columns,
        in sub-chunks that stay in cache."""
        k, size = theta.shape
        b = np.empty((k, size), dtype=np.complex128)
        t = np.empty((k, size), dtype=np.complex128)
        gram = np.empty((3, k, k, size), dtype=np.complex128)
        u = self.exact_exponential(theta)
        for start in range(0, size, _SUB):
            sl = slice(start, min(start + _SUB, size))
            x = self.atoms(theta[:, sl], u=u[sl])  # (A, 2K, width)
            zp = block.z[:, sl].T  # (A, width), zero where unused
            if block.weight is None and not self.weighted:
                xw, wz = x, zp  # the columns are zero where absent
            else:
                w = self.w2 if block.weight is None else self.w2[:, None] * block.weight[:, sl]
                xw = x * (w if w.ndim == 1 else w.T[:, None, :])
                wz = zp * (w if w.ndim == 1 else w.T)
            xc = np.conj(x)
            g = np.matmul(xc, np.swapaxes(xw, 1, 2))  # (A, 2K, 2K)
            d = np.matmul(xc, wz[:, :, None])[..., 0]
            gt = np.moveaxis(g, 0, -1)
            gram[0, :, :, sl] = gt[:k, :k]
            gram[1, :, :, sl] = gt[:k, k:]
            gram[2, :, :, sl] = gt[k:, k:]
            b[:, sl] = d[:, :k].T
            t[:, sl] = d[:, k:].T
        return b, t, gram

    def normal_equations(self, ev: Evaluation) -> tuple[np.ndarray, np.ndarray]:
        """Gauss-Newton system in ``theta`` (see :meth:`SweepModel.normal_equations`).

        With ``D = F diag(a)``: complex amplitudes give
        ``H = Re(D^H D - D^H E G^-1 E^H D)``; real ones project on the real span
        of the columns, ``H = diag(a) [Re F^H F - Re(E^H F)^T (Re G)^-1
        Re(E^H F)] diag(a)``.  Both have the gradient ``Re(D^H r)``.
        """
        g1, g2 = ev.gram[1], ev.gram[2]
        a = ev.a
        if self.physical:
            ar = a.real
            c = np.ascontiguousarray(g1.real)
            m = g2.real - np.einsum("lia,lja->ija", c, cho_solve(ev.low.real, c).real)
            hessian = ar[:, None, :] * ar[None, :, :] * m
            s1a = np.einsum("lka,la->ka", np.conj(g1), a)
            gradient = ar * (ev.t1 - s1a).real
            return hessian, gradient
        ginv_g1 = cho_solve(ev.low, g1)
        m_c = g2 - np.einsum("lia,lja->ija", np.conj(g1), ginv_g1)
        hessian = (np.conj(a)[:, None, :] * a[None, :, :] * m_c).real
        s1a = np.einsum("lka,la->ka", np.conj(g1), a)
        gradient = (np.conj(a) * (ev.t1 - s1a)).real
        return hessian, gradient

    def fit_vectors(self, theta: np.ndarray, a: np.ndarray) -> np.ndarray:
        """``E a`` on the grid places, (width, A) complex128 (zero where absent)."""
        out = np.empty((self.width, theta.shape[1]), dtype=np.complex128)
        u = self.exact_exponential(theta)
        for start in range(0, theta.shape[1], _SUB):
            sl = slice(start, min(start + _SUB, theta.shape[1]))
            e = self.atoms(theta[:, sl], derivative=False, u=u[sl])  # (A, K, width)
            out[:, sl] = np.einsum("akw,ka->wa", e, a[:, sl])
        return out

    def residual_vectors(self, block: Block, theta: np.ndarray, a: np.ndarray) -> np.ndarray:
        """``z - E a`` with this model's exact columns (zero at unused samples)."""
        r = block.z.copy()
        if theta.shape[0]:
            r -= self.fit_vectors(theta, a)
        r *= self.present[:, None] if block.weight is None else block.weight
        return r

    def nominal_residual(self, block: Block, theta: np.ndarray, a: np.ndarray) -> np.ndarray:
        """The residual the detection looks at: with harmonics, the exact one (a
        found path's ghosts leave the residual with it)."""
        if not self.harmonic:
            return super().nominal_residual(block, theta, a)
        return self.residual_vectors(block, theta, a)
