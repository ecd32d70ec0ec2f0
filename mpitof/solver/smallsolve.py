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


def cho_solve(low: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve ``(l l^H) x = b`` for a stack of Cholesky factors.

    Parameters
    ----------
    low : (K, K, P) ndarray
        Factors from :func:`cholesky`.
    b : (K, P) or (K, R, P) ndarray
        Right-hand sides.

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
        y[i] = t / low[i, i]
    x = np.empty_like(y)
    for i in range(k - 1, -1, -1):
        t = y[i].copy()
        for m in range(i + 1, k):
            t -= np.conj(low[m, i]) * x[m]
        x[i] = t / low[i, i].real
    return x[:, 0, :] if vec else x


def solve_hermitian(a: np.ndarray, b: np.ndarray, *, pivot_rtol: float = PIVOT_RTOL) -> np.ndarray:
    """Solve ``a x = b`` for a stack of Hermitian positive semi-definite matrices.

    Parameters
    ----------
    a : (K, K, P) ndarray
    b : (K, P) or (K, R, P) ndarray
    pivot_rtol : float, optional
        See :func:`cholesky`.

    Returns
    -------
    x : ndarray, shape of ``b``
    """
    return cho_solve(cholesky(a, pivot_rtol=pivot_rtol), b)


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
        paths as the samples allow) gives at most the float range's largest value.
    """
    k = a.shape[0]
    low = cholesky(a, pivot_rtol=pivot_rtol)
    eye = np.zeros((k, k, a.shape[2]), dtype=a.dtype)
    for i in range(k):
        eye[i, i] = 1.0
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        inv = cho_solve(low, eye)
    big = np.finfo(np.float64).max
    return np.stack([np.nan_to_num(np.abs(inv[i, i].real), nan=big, posinf=big) for i in range(k)])
