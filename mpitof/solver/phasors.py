"""From raw 4-bucket counts to phasors, saturation flags and the noise level.

The four buckets of one frequency sample the correlation at ``q pi / 2``,
``m_q = C + A cos(q pi / 2 + psi)``.  The paper's eq. 4 turns them into the phasor
``z = (m0 - m2) + 1j (m3 - m1) = 2 A exp(1j psi)``.  The fourth combination,
``w = (m0 + m2) - (m1 + m3)``, has mean zero whatever the scene, and the variance
of its noise is that of z's noise: ``var w = sum_q var m_q = E|n_z|^2``.  It measures
the noise of every pixel and frequency without knowing the signal, which is what
:func:`estimate_noise_sigma` builds on.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from mpitof.errors import SolverError

#: Buckets per frequency.
BUCKETS = 4
#: Bins of the DC level in the noise regression.
_NOISE_BINS = 64


def phasors(raw: np.ndarray, *, dtype: type = np.complex128) -> np.ndarray:
    """Phasors of a raw sweep stack (paper eq. 4).

    Parameters
    ----------
    raw : (F, 4, ...) ndarray of int, uint or float
        Counts of the four buckets per frequency, e.g. (F, 4, H, W) uint16.
    dtype : {numpy.complex128, numpy.complex64}, optional
        Output type (default complex128).

    Returns
    -------
    z : (..., F) complex ndarray
        ``(m0 - m2) + 1j (m3 - m1)`` per pixel and frequency, e.g. (H, W, F).
        Differences are taken in floating point, so unsigned counts do not wrap.

    Raises
    ------
    SolverError
        If ``raw`` is not a numeric array of shape (F, 4, ...) or ``dtype`` is not
        complex64/complex128.
    """
    raw = _check_raw(raw)
    out_dtype = np.dtype(dtype)
    if out_dtype not in (np.complex64, np.complex128):
        raise SolverError(f"dtype must be complex64 or complex128, got {out_dtype}")
    real = np.float32 if out_dtype == np.complex64 else np.float64
    m = [raw[:, q].astype(real) for q in range(BUCKETS)]
    z = np.empty(m[0].shape, dtype=out_dtype)
    np.subtract(m[0], m[2], out=z.real)
    np.subtract(m[3], m[1], out=z.imag)
    return np.moveaxis(z, 0, -1).copy()


def saturation_mask(raw: np.ndarray, *, full_scale: float | None = None) -> np.ndarray:
    """Samples where any bucket reached the ADC's full scale.

    Parameters
    ----------
    raw : (F, 4, ...) ndarray
        Raw counts.
    full_scale : float, optional
        The saturated value; defaults to the largest value of an unsigned integer
        dtype (65535 for uint16).  Required for other dtypes.

    Returns
    -------
    mask : (..., F) bool ndarray
        True where the sample is saturated: pass it as ``decompose(mask=...)`` to
        leave that pixel's sample at that frequency out of the fit.

    Raises
    ------
    SolverError
        If ``raw`` has the wrong shape or ``full_scale`` is needed and missing.
    """
    raw = _check_raw(raw)
    if full_scale is None:
        if raw.dtype.kind != "u":
            raise SolverError(
                f"full_scale must be given for raw counts of dtype {raw.dtype} "
                "(it defaults only for unsigned integers)"
            )
        full_scale = float(np.iinfo(raw.dtype).max)
    sat: NDArray[np.bool_] = np.any(raw >= full_scale, axis=1)  # (F, ...)
    return np.moveaxis(sat, 0, -1).copy()


def estimate_noise_sigma(
    raw: np.ndarray, *, mask: np.ndarray | None = None, full_scale: float | None = None
) -> np.ndarray:
    """Per-pixel phasor noise ``sqrt(E|n|^2)`` estimated from the raw counts alone.

    Parameters
    ----------
    raw : (F, 4, ...) ndarray
        Raw counts of a sweep (F >= 2).
    mask : (..., F) bool ndarray, optional
        Samples to leave out (True = exclude).  Saturated samples are always left out
        (``full_scale`` as in :func:`saturation_mask`; for non-unsigned dtypes
        nothing is treated as saturated unless ``full_scale`` is given).
    full_scale : float, optional
        See :func:`saturation_mask`.

    Returns
    -------
    sigma : (...) float64 ndarray
        ``sqrt(E|n|^2)`` of the phasor noise per sample, in counts, per pixel: the
        ``noise_sigma`` that :func:`decompose` expects.

    Raises
    ------
    SolverError
        If ``raw`` has the wrong shape, F < 2, or no sample is usable.

    Notes
    -----
    The null combination ``w = (m0 + m2) - (m1 + m3)`` is pure noise with
    ``var w = E|n_z|^2``.  Shot noise plus read noise make this variance affine in
    the DC level ``S = m0 + m1 + m2 + m3`` (``var = g (S - 4 o) + 4 sigma_r^2`` for
    gain g, offset o and read noise sigma_r, all unknown here).  The estimator
    removes each pixel's mean of ``w`` over frequency (robust to a fixed bucket
    mismatch), bins all samples of the sweep by S into quantile bins, and fits
    ``var = alpha S + beta`` to the bin means of ``w^2`` by weighted least squares.
    Each pixel's sigma^2 is then the fit at its mean S.  With 19,200 pixels x 77
    frequencies each bin holds ~23,000 samples, so the fitted sigma^2 is good to
    about 1 %; a single pixel's own ``mean(w^2)`` would only be good to 16 %.  If
    the fit has a negative slope (not shot-noise limited), the pooled mean of
    ``w^2`` is used for every pixel.
    """
    raw = _check_raw(raw)
    n_freq = raw.shape[0]
    if n_freq < 2:
        raise SolverError("estimate_noise_sigma needs at least 2 frequencies")
    pix_shape = raw.shape[2:]
    m = raw.reshape(n_freq, BUCKETS, -1).astype(np.float64)  # (F, 4, P)
    w = (m[:, 0] + m[:, 2]) - (m[:, 1] + m[:, 3])  # (F, P)
    level = m.sum(axis=1)  # (F, P)
    usable = np.ones(w.shape, dtype=bool)
    if full_scale is not None or raw.dtype.kind == "u":
        fs = float(np.iinfo(raw.dtype).max) if full_scale is None else float(full_scale)
        usable &= ~np.any(m >= fs, axis=1)
    if mask is not None:
        mk = np.asarray(mask)
        if mk.dtype != np.bool_:
            raise SolverError(f"mask must be a bool array, got {mk.dtype}")
        try:
            mk = np.broadcast_to(mk, pix_shape + (n_freq,))
        except ValueError:
            raise SolverError(
                f"mask of shape {mk.shape} does not match raw's pixels and frequencies "
                f"{pix_shape + (n_freq,)}"
            ) from None
        usable &= ~np.moveaxis(mk.reshape(-1, n_freq), -1, 0)
    n_use = usable.sum(axis=0)  # (P,)
    if not np.any(n_use >= 2):
        raise SolverError("no pixel has two usable samples to estimate the noise from")
    # Remove each pixel's mean of w (a fixed bucket mismatch); correct the dof.
    wsum = np.where(usable, w, 0.0).sum(axis=0)
    mean_w = np.where(n_use > 0, wsum / np.maximum(n_use, 1), 0.0)
    dev2 = np.where(usable, (w - mean_w) ** 2, 0.0)
    dof_fix = np.where(n_use >= 2, n_use / np.maximum(n_use - 1, 1), 0.0)
    dev2 *= dof_fix
    use = usable & (n_use >= 2)[None, :]
    s_use = level[use]
    d_use = dev2[use]
    mean_level = np.where(n_use > 0, np.where(usable, level, 0.0).sum(axis=0) / np.maximum(n_use, 1), 0.0)
    pooled = float(d_use.mean())
    alpha, beta = _affine_fit(s_use, d_use)
    if alpha < 0.0:
        alpha, beta = 0.0, pooled
    var = alpha * mean_level + beta
    # Pixels below the smallest level seen by the fit keep the fit's lowest value.
    floor = max(alpha * float(s_use.min()) + beta, 1e-12 * max(pooled, 1e-300))
    var = np.maximum(var, floor)
    return np.sqrt(var).reshape(pix_shape)


def _affine_fit(level: np.ndarray, dev2: np.ndarray) -> tuple[float, float]:
    """Weighted least-squares ``dev2 ~ alpha * level + beta`` over quantile bins."""
    n_bins = int(min(_NOISE_BINS, max(1, level.size // 64)))
    order = np.argsort(level, kind="stable")
    groups = np.array_split(order, n_bins)
    x = np.array([level[g].mean() for g in groups])
    y = np.array([dev2[g].mean() for g in groups])
    n = np.array([g.size for g in groups], dtype=np.float64)
    if n_bins < 2 or np.ptp(x) <= 1e-9 * max(abs(x).max(), 1.0):
        return 0.0, float(np.sum(n * y) / np.sum(n))
    # var(mean of w^2 in a bin) ~ 2 y^2 / n for Gaussian w.
    wt = n / np.maximum(y, 1e-300) ** 2
    design = np.stack([x, np.ones_like(x)], axis=1)
    lhs = design.T @ (design * wt[:, None])
    rhs = design.T @ (wt * y)
    alpha, beta = np.linalg.solve(lhs, rhs)
    return float(alpha), float(beta)


def _check_raw(raw: object) -> np.ndarray:
    if not isinstance(raw, np.ndarray):
        raise SolverError(f"raw must be a numpy array, got {type(raw).__name__}")
    if raw.dtype.kind not in "uif":
        raise SolverError(f"raw must hold integer or float counts, got {raw.dtype}")
    if raw.ndim < 2 or raw.shape[1] != BUCKETS:
        raise SolverError(f"raw must have shape (F, 4, ...), got {raw.shape}")
    return raw
