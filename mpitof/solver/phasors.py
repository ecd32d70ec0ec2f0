"""From raw N-bucket counts to phasors, saturation flags and the noise level.

The four buckets of one frequency sample the correlation at ``q pi / 2``,
``m_q = C + A cos(q pi / 2 + psi)``.  The paper's eq. 4 turns them into the phasor
``z = (m0 - m2) + 1j (m3 - m1) = 2 A exp(1j psi)``.  The fourth combination,
``w = (m0 + m2) - (m1 + m3)``, has mean zero whatever the scene, and the variance
of its noise is that of z's noise: ``var w = sum_q var m_q = E|n_z|^2``.  It measures
the noise of every pixel and frequency without knowing the signal, which is what
:func:`estimate_noise_sigma` builds on.

With N buckets (the board's 8; any even N >= 4 here) bucket ``q`` samples
``2 pi q / N`` and the phasor is the DFT at the fundamental's bin scaled to match
eq. 4, ``z = (4/N) sum_q m_q exp(-2j pi q / N)``: harmonic ``m`` of the correlation
reaches it only when ``m = +-1 mod N``, so 8 buckets reject the 3rd and 5th.  For
N = 4 this is eq. 4 to the last bit.  The even bins ``k = 2, 4, .., N/2`` see only
even harmonics, which a symmetric correlation has none of: they are the null
combinations (``N/2 - 1`` real degrees of freedom), and with equal, independent
bucket noise ``sigma_b^2`` they give ``E|n_z|^2 = 16 sigma_b^2 / N``, half of
4-bucket's at N = 8.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from mpitof.errors import SolverError

#: Buckets per frequency of the paper's camera (and of a 1.0 board).
BUCKETS = 4
#: Bins of the DC level in the noise regression.
_NOISE_BINS = 64


def phasors(raw: np.ndarray, *, dtype: type = np.complex128) -> np.ndarray:
    """Phasors of a raw sweep stack (paper eq. 4).

    Parameters
    ----------
    raw : (F, N, ...) ndarray of int, uint or float
        Counts of the N buckets per frequency (N >= 3), e.g. (F, 4, H, W) uint16.
    dtype : {numpy.complex128, numpy.complex64}, optional
        Output type (default complex128).

    Returns
    -------
    z : (..., F) complex ndarray
        ``(4/N) sum_q m_q exp(-2j pi q / N)`` per pixel and frequency, e.g. (H, W,
        F); for N = 4, ``(m0 - m2) + 1j (m3 - m1)``.  Sums are taken in floating
        point, so unsigned counts do not wrap.

    Raises
    ------
    SolverError
        If ``raw`` is not a numeric array of shape (F, N, ...) with N >= 3 or
        ``dtype`` is not complex64/complex128.

    Notes
    -----
    The weights use exact signs at quarter turns (``cos(pi/2) = 0``), so the
    in-phase and quadrature parts of a sinusoid are exact where eq. 4 is.
    """
    raw = _check_raw(raw)
    out_dtype = np.dtype(dtype)
    if out_dtype not in (np.complex64, np.complex128):
        raise SolverError(f"dtype must be complex64 or complex128, got {out_dtype}")
    real = np.float32 if out_dtype == np.complex64 else np.float64
    n = raw.shape[1]
    if n != BUCKETS:
        re, im = _dft_bin(raw, 1, np.float64)
        z = np.empty(re.shape, dtype=out_dtype)
        z.real = re * (4.0 / n)
        z.imag = im * (4.0 / n)
        return np.moveaxis(z, 0, -1).copy()
    m = [raw[:, q].astype(real) for q in range(BUCKETS)]
    z = np.empty(m[0].shape, dtype=out_dtype)
    np.subtract(m[0], m[2], out=z.real)
    np.subtract(m[3], m[1], out=z.imag)
    return np.moveaxis(z, 0, -1).copy()


def _unit(k: int, n: int) -> tuple[float, float]:
    """``(cos, sin)`` of ``2 pi k / n``, exact at quarter turns."""
    k %= n
    if (4 * k) % n == 0:
        return ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[4 * k // n]
    angle = 2.0 * np.pi * k / n
    return float(np.cos(angle)), float(np.sin(angle))


def _dft_bin(raw: np.ndarray, k: int, real: type) -> tuple[np.ndarray, np.ndarray]:
    """Real and imaginary parts of ``sum_q raw[:, q] exp(-2j pi k q / N)``, (F, ...) each."""
    n = raw.shape[1]
    re = np.zeros((raw.shape[0], *raw.shape[2:]), dtype=real)
    im = np.zeros_like(re)
    for q in range(n):
        cos, sin = _unit(k * q, n)
        m: np.ndarray = raw[:, q].astype(real)
        for weight, out in ((cos, re), (-sin, im)):
            if weight == 1.0:
                out += m
            elif weight == -1.0:
                out -= m
            elif weight != 0.0:
                out += weight * m
    return re, im


def saturation_mask(raw: np.ndarray, *, full_scale: float | None = None) -> np.ndarray:
    """Samples where any bucket reached the ADC's full scale.

    Parameters
    ----------
    raw : (F, N, ...) ndarray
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
    raw : (F, N, ...) ndarray
        Raw counts of a sweep (F >= 2), N even (4 or 8 from the board).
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
        If ``raw`` has the wrong shape, N is odd (no null combination), F < 2, or
        no sample is usable.

    Notes
    -----
    The null combination ``w = (m0 + m2) - (m1 + m3)`` is pure noise with
    ``var w = E|n_z|^2``.  Shot noise plus read noise make this variance affine in
    the DC level ``S = m0 + m1 + m2 + m3`` (``var = g (S - 4 o) + 4 sigma_r^2`` for
    gain g, offset o and read noise sigma_r, all unknown here).  The estimator
    removes from ``w`` each pixel's mean over frequency (robust to a fixed bucket
    mismatch) and, with 8 or more usable samples, its least-squares fit on the
    real and imaginary parts of the pixel's phasor: a gain mismatch ``tau`` of the
    pixel's two taps leaks ``~tau`` times the signal into ``w``, linearly in ``z``,
    which at a 1 % mismatch would otherwise read as noise 30 % too high (the two
    fitted terms cost two degrees of freedom, which the estimate corrects for).
    It bins all samples of the sweep by S into quantile bins, and fits
    ``var = alpha S + beta`` to the bin means of ``w^2`` by weighted least squares.
    Each pixel's sigma^2 is then the fit at its mean S.  With 19,200 pixels x 77
    frequencies each bin holds ~23,000 samples, so the fitted sigma^2 is good to
    about 1 %; a single pixel's own ``mean(w^2)`` would only be good to 16 %.  If
    the fit has a negative slope (not shot-noise limited), the pooled mean of
    ``w^2`` is used for every pixel.

    With N buckets the null combinations are the even DFT bins ``X_k``, ``k = 2,
    4, .., N/2`` (module Notes): each real part of a complex bin has variance
    ``N sigma_b^2 / 2``, the real bin ``N/2`` has ``N sigma_b^2``, and
    ``E|n_z|^2 = 16 sigma_b^2 / N``.  Each part's pixel mean is removed as for
    ``w``, and their normalised squares are averaged (``N/2 - 1`` degrees of
    freedom: 3 at N = 8) before the same fit in ``S = sum_q m_q``.  For N = 4 this
    is ``w`` itself.
    """
    samples = noise_samples(raw, mask=mask, full_scale=full_scale)
    return fit_noise([samples]).sigma(samples)


@dataclasses.dataclass(frozen=True, eq=False)
class NoiseSamples:
    """The per-pixel part of :func:`estimate_noise_sigma` for some pixels of a sweep.

    Attributes
    ----------
    level : (F, P) float64 ndarray
        DC level ``S`` of each sample.
    dev2 : (F, P) float64 ndarray
        Squared residual of each sample's null combination(s).
    use : (F, P) bool ndarray
        Samples the pooled fit uses.
    mean_level : (P,) float64 ndarray
        Each pixel's mean ``S`` over its usable samples.
    pix_shape : tuple of int
        The pixel shape of the raw counts (P pixels).
    """

    level: np.ndarray
    dev2: np.ndarray
    use: np.ndarray
    mean_level: np.ndarray
    pix_shape: tuple[int, ...]


@dataclasses.dataclass(frozen=True)
class NoiseFit:
    """The pooled fit ``var = alpha S + beta`` of :func:`estimate_noise_sigma`, floored."""

    alpha: float
    beta: float
    floor: float

    def sigma(self, samples: NoiseSamples) -> np.ndarray:
        """``sqrt(E|n|^2)`` per pixel of ``samples``, shaped as its raw counts' pixels."""
        var = np.maximum(self.alpha * samples.mean_level + self.beta, self.floor)
        sigma: np.ndarray = np.sqrt(var).reshape(samples.pix_shape)
        return sigma


def noise_samples(
    raw: np.ndarray, *, mask: np.ndarray | None = None, full_scale: float | None = None
) -> NoiseSamples:
    """What each pixel contributes to :func:`estimate_noise_sigma` (arguments as there).

    Every value is computed from the pixel's own samples, so the samples of blocks
    of pixels, pooled by :func:`fit_noise` in the pixels' order, give the noise of
    the whole sweep bit for bit.

    Raises
    ------
    SolverError
        If ``raw`` has the wrong shape, N is odd or F < 2.
    """
    raw = _check_raw(raw)
    n_freq = raw.shape[0]
    if n_freq < 2:
        raise SolverError("estimate_noise_sigma needs at least 2 frequencies")
    n_buckets = raw.shape[1]
    if n_buckets % 2:
        raise SolverError(f"estimate_noise_sigma needs an even bucket count, got {n_buckets}")
    pix_shape = raw.shape[2:]
    m = raw.reshape(n_freq, n_buckets, -1).astype(np.float64)  # (F, N, P)
    level = m.sum(axis=1)  # (F, P)
    usable = np.ones(level.shape, dtype=bool)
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
    # A pixel's null parts lose a mean, or a mean and the two signal leaks.
    detrend = n_use >= _DETREND_SAMPLES
    removed = np.where(detrend, 3, 1)
    dof_fix = np.where(n_use > removed, n_use / np.maximum(n_use - removed, 1), 0.0)
    fundamental = _dft_bin(m, 1, np.float64)
    if n_buckets == BUCKETS:
        w = (m[:, 0] + m[:, 2]) - (m[:, 1] + m[:, 3])  # (F, P)
        dev2 = _centred_square(w, usable, n_use, fundamental, detrend)
    else:
        # sum over null parts c of (c - mean c)^2 / var-factor, then E|n_z|^2 = 16/N of the mean.
        parts = _null_parts(m)
        dev2 = np.zeros(level.shape)
        for c, v in parts:
            dev2 += _centred_square(c, usable, n_use, fundamental, detrend) / v
        dev2 *= 16.0 / (n_buckets * len(parts))
    dev2 *= dof_fix
    use = usable & (n_use >= 2)[None, :]
    mean_level = np.where(n_use > 0, np.where(usable, level, 0.0).sum(axis=0) / np.maximum(n_use, 1), 0.0)
    return NoiseSamples(level, dev2, use, mean_level, tuple(pix_shape))


def fit_noise(blocks: Sequence[NoiseSamples]) -> NoiseFit:
    """The pooled fit of :func:`estimate_noise_sigma` over the samples of blocks of pixels.

    Parameters
    ----------
    blocks : sequence of NoiseSamples
        From :func:`noise_samples` of consecutive blocks of the sweep's pixels
        (e.g. bands of rows), in order: the result is then that of the whole sweep.

    Raises
    ------
    SolverError
        If no pixel has two usable samples.
    """
    if len(blocks) == 1:
        level, dev2, use = blocks[0].level, blocks[0].dev2, blocks[0].use
    else:
        level, dev2, use = (np.concatenate([getattr(b, name) for b in blocks], axis=1)
                            for name in ("level", "dev2", "use"))
    if not use.any():
        raise SolverError("no pixel has two usable samples to estimate the noise from")
    s_use = level[use]
    d_use = dev2[use]
    pooled = float(d_use.mean())
    alpha, beta = _affine_fit(s_use, d_use)
    if alpha < 0.0:
        alpha, beta = 0.0, pooled
    # Pixels below the smallest level seen by the fit keep the fit's lowest value.
    floor = max(alpha * float(s_use.min()) + beta, 1e-12 * max(pooled, 1e-300))
    return NoiseFit(float(alpha), float(beta), float(floor))


def _centred_square(
    w: np.ndarray,
    usable: np.ndarray,
    n_use: np.ndarray,
    fundamental: tuple[np.ndarray, np.ndarray],
    detrend: np.ndarray,
) -> np.ndarray:
    """Squared residual of each pixel's null part ``w`` over its usable samples (F, P).

    Where ``detrend`` (enough samples), ``w`` is fitted by least squares with a
    constant and the real and imaginary parts of the fundamental's bin, so a
    mismatch of the pixel's two taps, which leaks a small multiple of the signal
    into the null parts, is not taken for noise; elsewhere only the mean is
    removed.  0 where not usable.
    """
    u = usable.astype(np.float64)
    wsum = (u * w).sum(axis=0)
    mean_w = np.where(n_use > 0, wsum / np.maximum(n_use, 1), 0.0)
    resid = w - mean_w
    if np.any(detrend):
        # Centred regressors, so the constant separates from the two leaks.
        x, y = (np.where(usable, r, 0.0) for r in fundamental)
        x = x - x.sum(axis=0) / np.maximum(n_use, 1)
        y = y - y.sum(axis=0) / np.maximum(n_use, 1)
        x *= u
        y *= u
        sxx, sxy, syy = (x * x).sum(axis=0), (x * y).sum(axis=0), (y * y).sum(axis=0)
        rx, ry = (x * resid).sum(axis=0), (y * resid).sum(axis=0)
        det = sxx * syy - sxy * sxy
        ok = detrend & (det > 1e-12 * np.maximum(sxx * syy, 1e-300))
        safe = np.where(ok, det, 1.0)
        cx = np.where(ok, (syy * rx - sxy * ry) / safe, 0.0)
        cy = np.where(ok, (sxx * ry - sxy * rx) / safe, 0.0)
        resid = resid - cx * x - cy * y
    return np.where(usable, resid**2, 0.0)


#: Fewest usable samples of a pixel for the two tap-mismatch leaks to be fitted out.
_DETREND_SAMPLES = 8


def _null_parts(m: np.ndarray) -> list[tuple[np.ndarray, float]]:
    """The real null combinations of N even buckets, each with its variance in ``sigma_b^2``."""
    n = m.shape[1]
    parts: list[tuple[np.ndarray, float]] = []
    for k in range(2, n // 2 + 1, 2):
        re, im = _dft_bin(m, k, np.float64)
        if 2 * k == n:  # the real Nyquist bin
            parts.append((re, float(n)))
        else:
            parts += [(re, n / 2.0), (im, n / 2.0)]
    return parts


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
    if raw.ndim < 2 or raw.shape[1] < 3:
        raise SolverError(f"raw must have shape (F, N, ...) with N >= 3 buckets, got {raw.shape}")
    return raw
