"""Batched solves of many tiny Hermitian systems, one per pixel.

The solver's per-pixel systems are K x K with K <= a handful (the number of
paths), for thousands of pixels at once.  ``numpy.linalg.solve`` on a (P, K, K)
stack spends most of its time per matrix; here the loops run over the K x K
entries and every step is one vectorised operation over all P pixels.

Matrices are stored *pixel-last*: ``a[i, j]`` is a (P,) array.
"""

from __future__ import annotations

import numpy as np

#: Relative floor of a Cholesky pivot (relative to the largest diagonal entry).
PIVOT_RTOL = 1e-13
#: Largest magnitude of an entry of an inverse factor (its square, summed over
#: up to 255 rows, stays inside the float range).
INVERSE_ENTRY_CAP = 1e150


def cholesky(a: np.ndarray, *, pivot_rtol: float = PIVOT_RTOL) -> np.ndarray:
    """Lower Cholesky factors of a stack of Hermitian positive semi-definite matrices.

    Parameters
    ----------
    a : (K, K, P) real or complex ndarray
        Hermitian in its first two axes; only the lower triangle is read.
    pivot_rtol : float, optional
        A pivot below ``pivot_rtol * max_i |a[i, i]|`` (per pixel; 1 if that
        diagonal is all zero) is raised to that floor, so a singular, nearly
        singular or slightly indefinite matrix gives a finite, regularised factor
        instead of NaN; past such a pivot the factors are held to
        ``|l_ij| <= sqrt(a_ii)`` (which a positive semi-definite matrix always
        meets), so they stay finite.

    Returns
    -------
    l : (K, K, P) ndarray, same dtype
        Lower triangular, ``l @ l^H ~ a`` (exact when ``a`` is well conditioned).
    """
    k = a.shape[0]
    low = np.zeros_like(a)
    scale = np.max(np.stack([np.abs(a[i, i].real) for i in range(k)]), axis=0)
    # The floor keeps every pivot positive, so even an indefinite or zero matrix
    # (rounding in a near-singular Schur complement) gives finite factors; an
    # all-zero diagonal gets the unit floor.
    floor = np.where(scale > 0.0, np.maximum(scale * pivot_rtol, 1e-290), 1.0)
    root_diag = [np.sqrt(np.maximum(np.abs(a[i, i].real), floor)) for i in range(k)]
    for j in range(k):
        s = a[j, j].real.copy()
        for m in range(j):
            s -= (low[j, m] * np.conj(low[j, m])).real
        d = np.sqrt(np.maximum(s, floor))
        low[j, j] = d
        inv = 1.0 / d
        for i in range(j + 1, k):
            t = a[i, j].copy()
            for m in range(j):
                t -= low[i, m] * np.conj(low[j, m])
            t *= inv
            # A positive semi-definite matrix has |l_ij|^2 <= a_ii.  Past a
            # floored pivot of an indefinite one the factors would grow without
            # bound (and overflow): hold them to that bound.
            mag = np.abs(t)
            cap = root_diag[i]
            over = mag > cap
            if np.any(over):
                t = np.where(over, t * (cap / np.where(over, mag, 1.0)), t)
            low[i, j] = t
    return low


def cho_solve(low: np.ndarray, b: np.ndarray, *, limit: float | None = None) -> np.ndarray:
    """Solve ``(l l^H) x = b`` for a stack of Cholesky factors.

    Parameters
    ----------
    low : (K, K, P) ndarray
        Factors from :func:`cholesky`.
    b : (K, P) or (K, R, P) ndarray
        Right-hand sides.
    limit : float, optional
        Hold every intermediate and final entry to ``|x| <= limit``.  For a
        search direction (the caller bounds the step and only accepts one that
        lowers its objective): the solve of a system that is singular to
        working precision then stays finite, where the substitutions would
        otherwise grow past the float range.  None (default): exact.

    Returns
    -------
    x : ndarray, shape of ``b``, dtype of ``low`` and ``b`` combined
    """
    k = low.shape[0]
    vec = b.ndim == 2
    rhs = b[:, None, :] if vec else b
    dtype = np.result_type(low, rhs)
    y = np.empty(rhs.shape, dtype=dtype)
    for i in range(k):
        t = rhs[i].astype(dtype, copy=True)
        for m in range(i):
            t -= low[i, m] * y[m]
        y[i] = _held(t / low[i, i], limit)
    x = np.empty_like(y)
    for i in range(k - 1, -1, -1):
        t = y[i].copy()
        for m in range(i + 1, k):
            t -= np.conj(low[m, i]) * x[m]
        x[i] = _held(t / low[i, i].real, limit)
    return x[:, 0, :] if vec else x


def _held(t: np.ndarray, limit: float | None) -> np.ndarray:
    """``t`` with every entry's magnitude held to ``limit`` (phase kept)."""
    if limit is None:
        return t
    mag = np.abs(t)
    over = mag > limit
    if not np.any(over):
        return t
    held: np.ndarray = np.where(over, t * (limit / np.where(over, mag, 1.0)), t)
    return held


def solve_hermitian(
    a: np.ndarray, b: np.ndarray, *, pivot_rtol: float = PIVOT_RTOL, limit: float | None = None
) -> np.ndarray:
    """Solve ``a x = b`` for a stack of Hermitian positive semi-definite matrices.

    Parameters
    ----------
    a : (K, K, P) ndarray
    b : (K, P) or (K, R, P) ndarray
    pivot_rtol : float, optional
        See :func:`cholesky`.
    limit : float, optional
        See :func:`cho_solve`.

    Returns
    -------
    x : ndarray, shape of ``b``
    """
    return cho_solve(cholesky(a, pivot_rtol=pivot_rtol), b, limit=limit)


def inverse_diagonal(a: np.ndarray, *, pivot_rtol: float = PIVOT_RTOL) -> np.ndarray:
    """Diagonal of ``a^-1`` for a stack of real symmetric positive semi-definite matrices.

    Parameters
    ----------
    a : (K, K, P) ndarray
    pivot_rtol : float, optional
        See :func:`cholesky`.

    Returns
    -------
    d : (K, P) float64 ndarray
        ``(a^-1)[i, i]``, >= 0 and finite: a nearly singular matrix (as many
        paths as the samples allow) gives a huge value, at most
        ``K * INVERSE_ENTRY_CAP**2``, never inf or NaN.

    Notes
    -----
    With ``a = l l^H``, ``(a^-1)[i, i] = sum_j |(l^-1)[j, i]|^2``: the columns of
    ``l^-1`` come from one forward substitution, no back substitution and no
    full inverse.  Each entry of ``l^-1`` is held to ``INVERSE_ENTRY_CAP`` so
    that neither the substitution nor the sum of squares leaves the float range
    (the factors' pivots are floored, so only a matrix that is singular to
    working precision gets there).
    """
    k = a.shape[0]
    low = cholesky(a, pivot_rtol=pivot_rtol)
    # Row i of l^-1 (pixel-last): inv[i][j] for j <= i.
    inv: list[list[np.ndarray]] = []
    for i in range(k):
        row = []
        for j in range(i + 1):
            t = np.where(i == j, 1.0, 0.0) - sum(
                (low[i, m] * inv[m][j] for m in range(j, i)), np.zeros(a.shape[2], dtype=low.dtype)
            )
            row.append(_held(t / low[i, i].real, INVERSE_ENTRY_CAP))
        inv.append(row)
    out = np.zeros((k, a.shape[2]))
    for i in range(k):
        for j in range(i, k):
            out[i] += np.abs(inv[j][i]) ** 2
    return out
