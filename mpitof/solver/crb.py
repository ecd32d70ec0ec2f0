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

With harmonics (:class:`~mpitof.solver.harmonics.Harmonics`) the atom is
``e_k = exp(j w d_k) + sum_i b_i exp(j s_i w d_k)`` and its derivative
``sum_s j s w b_s exp(j s w d_k)`` (``b_1 = 1``).  With physical amplitudes
(real, the phase known) the parameters are ``(d_1..d_K, a_1..a_K)`` and
``J = [ j w a_k e_k' | e_k ]``: for one path the amplitude no longer absorbs a
phase ramp, and the bound is ``sigma^2 / (2 a^2 sum w^2)`` instead of
``sigma^2 / (2 a^2 (sum w^2 - (sum w)^2 / N))`` -- 5.4 mm instead of 10.9 mm for
n = 1..77 at amplitude 1 and sigma 0.1.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from mpitof.constants import SPEED_OF_LIGHT_M_S
from mpitof.errors import SolverError
from mpitof.solver.atoms import AMPLITUDES
from mpitof.solver.checks import check_harmonics
from mpitof.solver.harmonics import Harmonics


def fisher_information(
    frequency_hz: np.ndarray,
    depth_m: np.ndarray,
    amplitude: np.ndarray,
    noise_sigma: float | np.ndarray,
    *,
    harmonics: Harmonics | None = None,
    amplitudes: str = "complex",
    weights: np.ndarray | None = None,
) -> np.ndarray:
    """Fisher information of depths and amplitudes, per pixel.

    Parameters
    ----------
    frequency_hz : (F,) array_like of float
        The actual frequencies, Hz.
    depth_m : (..., K) array_like of float
        True depths, metres.
    amplitude : (..., K) array_like of complex
        True amplitudes ``a_k`` (a real array is taken as zero phase; for
        ``amplitudes="physical"`` the real part is used).
    noise_sigma : float or (...) array_like
        ``sqrt(E|n|^2)`` per sample, > 0.
    harmonics : Harmonics, optional
        The atoms' harmonic orders (F rows), as for :func:`decompose`.
    amplitudes : {"complex", "physical"}, optional
        Complex amplitudes (default) or real ones (phase known).
    weights : (F,) array_like of float, optional
        A factor on each frequency's term (``|h(f)|^2`` for a response ``h``
        that scales the signal but not the noise); default 1.

    Returns
    -------
    fim : (..., 3K, 3K) or (..., 2K, 2K) float64 ndarray
        In the parameter order (d_1..d_K, Re a_1..Re a_K, Im a_1..Im a_K), or
        (d_1..d_K, a_1..a_K) for ``"physical"``; depth in metres.

    Raises
    ------
    SolverError
        If shapes disagree, ``noise_sigma`` is not > 0, ``harmonics`` does not
        have F rows, ``amplitudes`` is not one of the two models or ``weights``
        is not F finite values >= 0.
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
    if amplitudes not in AMPLITUDES:
        raise SolverError(
            f"amplitudes must be one of {', '.join(map(repr, AMPLITUDES))}, got {amplitudes!r}"
        )
    harm = check_harmonics(harmonics, f.size)
    w = 4.0 * np.pi * f / SPEED_OF_LIGHT_M_S  # (F,)
    phase = d[..., None, :] * w[:, None]  # (..., F, K)
    e = np.exp(1j * phase)
    de = 1j * w[:, None] * e
    if harm is not None:
        for order, coef in zip(harm.orders.tolist(), harm.coefficients.T, strict=True):
            ghost = coef[:, None] * np.exp(1j * order * phase)
            e = e + ghost
            de = de + 1j * order * w[:, None] * ghost
    if amplitudes == "physical":
        jac = np.concatenate([de * a.real[..., None, :], e], axis=-1)
    else:
        jac = np.concatenate([de * a[..., None, :], e, 1j * e], axis=-1)
    if weights is not None:
        wt = np.asarray(weights, dtype=np.float64)
        if wt.shape != f.shape or not np.all(np.isfinite(wt)) or np.any(wt < 0.0):
            raise SolverError(f"weights must be ({f.size},) finite and >= 0, got shape {wt.shape}")
        jac = jac * np.sqrt(wt)[:, None]
    # Re(J^H J) = Jr^T Jr + Ji^T Ji, as one real product (a matmul, several times
    # faster than the einsum over a frame of pixels).
    jr = np.concatenate([jac.real, jac.imag], axis=-2)
    fim: NDArray[np.float64] = np.swapaxes(jr, -1, -2) @ jr
    return fim * (2.0 / s**2)[..., None, None]


def crb_depth_std(
    frequency_hz: np.ndarray,
    depth_m: np.ndarray,
    amplitude: np.ndarray,
    noise_sigma: float | np.ndarray,
    *,
    harmonics: Harmonics | None = None,
    amplitudes: str = "complex",
) -> np.ndarray:
    """Cramer-Rao standard deviation of each depth, metres.

    Parameters
    ----------
    frequency_hz, depth_m, amplitude, noise_sigma, harmonics, amplitudes
        As for :func:`fisher_information`.

    Returns
    -------
    std : (..., K) float64 ndarray
        ``sqrt(diag(I^-1))`` of the depth parameters (amplitudes as nuisance
        parameters).  A path of zero amplitude is no path: its bound is
        infinite and it is left out of the other paths' information.
        Infinite where the information of the remaining paths is singular
        (coincident paths).
    """
    fim = fisher_information(
        frequency_hz, depth_m, amplitude, noise_sigma, harmonics=harmonics, amplitudes=amplitudes
    )
    k = np.asarray(depth_m).shape[-1]
    amp = np.asarray(amplitude, dtype=np.complex128)
    absent = (amp.real if amplitudes == "physical" else amp) == 0.0  # (..., K)
    n_par = fim.shape[-1]
    gone = np.concatenate([absent] * (n_par // k), axis=-1)  # (..., P)
    eye = np.eye(n_par)
    # Drop the absent paths' parameters: identity rows and columns.
    keep2 = ~gone[..., :, None] & ~gone[..., None, :]
    fim = np.where(keep2, fim, np.where(gone[..., :, None], eye, 0.0))
    out = np.full(fim.shape[:-2] + (k,), np.inf)
    # Scale to unit diagonal before inverting: depth and amplitude differ in units.
    diag = np.sqrt(np.abs(np.einsum("...ii->...i", fim)))
    ok = np.all(diag > 0.0, axis=-1)
    scale = np.where(diag > 0.0, diag, 1.0)
    norm = fim / (scale[..., :, None] * scale[..., None, :])
    cond = np.linalg.cond(np.where(ok[..., None, None], norm, eye))
    ok &= np.isfinite(cond) & (cond < 1e15)
    safe = np.where(ok[..., None, None], norm, eye)
    inv = np.linalg.inv(safe)
    var = np.einsum("...ii->...i", inv)[..., :k] / scale[..., :k] ** 2
    std = np.where(ok[..., None], np.sqrt(np.maximum(var, 0.0)), out)
    return np.where(absent, np.inf, std)
