"""Cramer-Rao bound of the multi-path model: the accuracy yardstick.

For ``z_n = sum_k a_k exp(1j w_n d_k) + noise`` with ``w_n = 4 pi f_n / c`` and
circular complex Gaussian noise of power ``sigma^2 = E|n|^2`` per sample, the
Fisher information of the real parameters
``p = (d_1..d_K, Re a_1..Re a_K, Im a_1..Im a_K)`` is

.. math::

    I(p) = \\frac{2}{\\sigma^2} \\operatorname{Re}(J^H J), \\qquad
    J = \\Bigl[\\; j w a_k e_k \\;\\Big|\\; e_k \\;\\Big|\\; j e_k \\;\\Bigr]

(Stoica & Nehorai, IEEE Trans. ASSP 37(5), 1989).  For one path on n = 1..N this
reduces to ``var(theta) >= 6 sigma^2 / (|a|^2 N (N^2 - 1))``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from mpitof.constants import SPEED_OF_LIGHT_M_S
from mpitof.errors import SolverError


def fisher_information(
    frequency_hz: np.ndarray,
    depth_m: np.ndarray,
    amplitude: np.ndarray,
    noise_sigma: float | np.ndarray,
) -> np.ndarray:
    """Fisher information of depths and complex amplitudes, per pixel.

    Parameters
    ----------
    frequency_hz : (F,) array_like of float
        The actual frequencies, Hz.
    depth_m : (..., K) array_like of float
        True depths, metres.
    amplitude : (..., K) array_like of complex
        True complex amplitudes ``a_k`` (a real array is taken as zero phase).
    noise_sigma : float or (...) array_like
        ``sqrt(E|n|^2)`` per sample, > 0.

    Returns
    -------
    fim : (..., 3K, 3K) float64 ndarray
        In the parameter order (d_1..d_K, Re a_1..Re a_K, Im a_1..Im a_K); depth in
        metres.

    Raises
    ------
    SolverError
        If shapes disagree or ``noise_sigma`` is not > 0.
    """
    f = np.asarray(frequency_hz, dtype=np.float64)
    d = np.asarray(depth_m, dtype=np.float64)
    a = np.asarray(amplitude, dtype=np.complex128)
    if f.ndim != 1 or d.ndim < 1 or d.shape != a.shape:
        raise SolverError(
            "frequency_hz must be (F,), depth_m and amplitude the same shape (..., K); "
            f"got {f.shape}, {d.shape}, {a.shape}"
        )
    s = np.asarray(noise_sigma, dtype=np.float64)
    if not np.all(np.isfinite(s)) or np.any(s <= 0.0):
        raise SolverError("noise_sigma must be finite and > 0")
    w = 4.0 * np.pi * f / SPEED_OF_LIGHT_M_S  # (F,)
    e = np.exp(1j * d[..., None, :] * w[:, None])  # (..., F, K)
    jac = np.concatenate([1j * w[:, None] * e * a[..., None, :], e, 1j * e], axis=-1)
    fim: NDArray[np.float64] = np.einsum("...fi,...fj->...ij", np.conj(jac), jac).real
    return fim * (2.0 / s**2)[..., None, None]


def crb_depth_std(
    frequency_hz: np.ndarray,
    depth_m: np.ndarray,
    amplitude: np.ndarray,
    noise_sigma: float | np.ndarray,
) -> np.ndarray:
    """Cramer-Rao standard deviation of each depth, metres.

    Parameters
    ----------
    frequency_hz, depth_m, amplitude, noise_sigma
        As for :func:`fisher_information`.

    Returns
    -------
    std : (..., K) float64 ndarray
        ``sqrt(diag(I^-1))`` of the depth parameters (amplitudes as nuisance
        parameters).  Infinite where the information is singular (coincident
        paths, zero amplitude).
    """
    fim = fisher_information(frequency_hz, depth_m, amplitude, noise_sigma)
    k = np.asarray(depth_m).shape[-1]
    out = np.full(fim.shape[:-2] + (k,), np.inf)
    # Scale to unit diagonal before inverting: depth and amplitude differ in units.
    diag = np.sqrt(np.abs(np.einsum("...ii->...i", fim)))
    ok = np.all(diag > 0.0, axis=-1)
    scale = np.where(diag > 0.0, diag, 1.0)
    norm = fim / (scale[..., :, None] * scale[..., None, :])
    cond = np.linalg.cond(np.where(ok[..., None, None], norm, np.eye(norm.shape[-1])))
    ok &= np.isfinite(cond) & (cond < 1e15)
    safe = np.where(ok[..., None, None], norm, np.eye(norm.shape[-1]))
    inv = np.linalg.inv(safe)
    var = np.einsum("...ii->...i", inv)[..., :k] / scale[..., :k] ** 2
    return np.where(ok[..., None], np.sqrt(np.maximum(var, 0.0)), out)
