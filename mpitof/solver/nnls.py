"""Non-negative least squares for many tiny systems at once (the physical model's
amplitudes).

Each pixel solves ``min_x x^T G x - 2 b^T x`` subject to ``x >= 0`` with ``G``
K x K real symmetric positive semi-definite (the real part of a Gram matrix)
and K a handful.  The unconstrained solution is kept where it is already
non-negative (most pixels); the others run the active-set method of Lawson &
Hanson (*Solving Least Squares Problems*, 1974, ch. 23), vectorised over pixels:
every step is one masked K x K solve (:mod:`mpitof.solver.smallsolve`) for all
the pixels still working.  Matrices are pixel-last, as in ``smallsolve``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from mpitof.solver.smallsolve import solve_hermitian

#: A dual value ``b - G x`` above this fraction of the largest ``|b|`` (per
#: pixel) lets a zero variable back in.
DUAL_RTOL = 1e-12


def nnls(g: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Non-negative least-squares solutions of a stack of small systems.

    Parameters
    ----------
    g : (K, K, A) float64 ndarray
        Symmetric positive semi-definite in its first two axes.
    b : (K, A) float64 ndarray

    Returns
    -------
    x : (K, A) float64 ndarray
        ``argmin_{x >= 0} x^T G x - 2 b^T x`` per pixel, finite; exact zeros
        for the variables at the bound.

    Notes
    -----
    Lawson-Hanson: start from x = 0 with every variable at the bound; move the
    variable of largest dual ``w = b - G x`` into the free set, solve on the
    free set, and while that solution has a non-positive entry step back along
    the segment to the first one that reaches 0 and return it to the bound.  A
    pixel ends when no dual is positive; the loop is bounded by ``3 K`` outer
    steps (finite termination needs at most ``2^K``, in practice ``<= K``).
    """
    k, size = b.shape
    x = solve_hermitian(g, b) if k else b.copy()
    bad = np.flatnonzero(np.any(x < 0.0, axis=0))
    if bad.size:
        x[:, bad] = _lawson_hanson(g[:, :, bad], b[:, bad])
    out: NDArray[np.float64] = np.maximum(x, 0.0)
    return out


def _masked_solve(g: np.ndarray, b: np.ndarray, free: np.ndarray) -> np.ndarray:
    """Solve on the free variables (others 0): fixed rows become identity rows."""
    k = g.shape[0]
    pair = free[:, None, :] & free[None, :, :]
    eye = np.eye(k)[:, :, None]
    gm = np.where(pair, g, eye)
    s = solve_hermitian(gm, np.where(free, b, 0.0))
    return np.where(free, s, 0.0)


def _lawson_hanson(g: np.ndarray, b: np.ndarray) -> np.ndarray:
    k, size = b.shape
    x = np.zeros((k, size))
    free = np.zeros((k, size), dtype=bool)
    tol = DUAL_RTOL * np.max(np.abs(b), axis=0, initial=0.0)
    working = np.ones(size, dtype=bool)
    cols = np.arange(size)
    for _ in range(3 * k):
        w = b - np.einsum("ija,ja->ia", g, x)
        cand = ~free & (w > tol[None, :])
        working &= cand.any(axis=0)
        if not working.any():
            break
        pick = np.argmax(np.where(cand, w, -np.inf), axis=0)
        free[pick[working], cols[working]] = True
        for _ in range(k):
            s = _masked_solve(g, b, free)
            neg = working[None, :] & free & (s <= 0.0)
            hit: NDArray[np.bool_] = np.asarray(neg.any(axis=0))
            if not hit.any():
                x = np.where(working[None, :], s, x)
                break
            # Step from x towards s until the first free variable reaches 0.
            # x >= 0 >= s on the hits, so the ratio lies in [0, 1].
            gap = np.maximum(x - s, np.finfo(np.float64).tiny)
            ratio = np.where(neg, x / gap, np.inf)
            alpha = np.clip(np.min(ratio, axis=0), 0.0, 1.0)
            alpha = np.where(hit, alpha, 1.0)
            step = np.where(working[None, :], alpha[None, :] * (s - x), 0.0)
            x = x + step
            zero: NDArray[np.bool_] = np.asarray(hit[None, :] & free & (x <= 0.0))
            # The variable that set alpha is at 0 up to rounding: send it back.
            first = np.argmin(ratio, axis=0)
            zero[first[hit], cols[hit]] = True
            free &= ~zero
            x = np.where(free, x, 0.0)
    return x
