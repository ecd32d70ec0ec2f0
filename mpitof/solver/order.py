"""Model order per pixel: when is the residual "within the noise"?

With complex Gaussian noise of power ``sigma^2 = E|n|^2`` per sample (``sigma^2/2``
per real part) and a correct k-path model fitted to N samples, the residual energy
is ``(sigma^2 / 2) chi^2`` with ``2N - 3k`` degrees of freedom (each path costs a
phase and a complex amplitude).  The stopping threshold for k paths is

.. math::

    \\varepsilon_0(k) = \\frac{\\sigma^2}{2}\\, \\chi^2_{2N-3k}{}^{-1}(1 - p_{fa}),

so a pixel whose true model has k paths gets a spurious (k+1)-th with probability
``p_fa`` (default 1e-3; a dark pixel is taken for a signal with the same
probability).  For N = 77 this is ``eps0 = 1.39 N sigma^2`` at k = 0 and
``1.34 N sigma^2`` at k = 2; ``p_fa = 1e-2`` gives 1.28 and 1.24: the paper's eps0 of
1.25-1.3 N sigma^2 with a stated false-alarm rate.  The chi-square law is
asymptotic (local linearisation of the fit); the measured rates match it (see
``tests/test_solver_order.py``).

When no noise level is given, a pixel stops at k paths when the residual of its
k-path fit is white: no periodogram value stands out of the noise level that the
residual itself gives (:func:`whiteness_threshold`, Fisher's g-test at the same
false-alarm rate).  That costs no fit beyond the answer, and it does not depend
on ``max_components``.  It tells paths from noise while the strongest path left
holds more than about 1/6 of the residual energy (up to 5 paths of equal
strength).  The OMP baseline, whose on-grid residual is never white at high SNR,
judges k atoms against the noise its (k+1)-atom fit leaves instead
(:func:`within_noise_ahead`).

Measured on 20,000-pixel synthetic frames (N = 77, K = 3, paths at 20 dB, PLL
frequencies, paths 1.5 Rayleigh widths apart):

=============================  ==================  ==================
                               sigma given         sigma estimated
=============================  ==================  ==================
spurious path (0, 1, 2 paths)  0.11, 0.08, 0.11 %  0.005, 0, 0.02 %
weak 2nd path found, -6 dB     16 %                70 %
weak 2nd path found, -3 dB     75 %                100 %
weak 2nd path found, 0 dB      100 %               100 %
=============================  ==================  ==================

The g-test is the more sensitive of the two for one weak path: it looks for the
path's peak, where the energy test waits for its energy to stand out of the sum
of all the noise.
(dB: per-sample SNR ``|a|^2 / sigma^2`` of the weak path beside one at 20 dB.)
"""

from __future__ import annotations

import functools

import numpy as np
import scipy.stats
from numpy.typing import NDArray

#: Default false-alarm probability of the stopping rule, per pixel and order.
DEFAULT_FALSE_ALARM = 1e-3


@functools.lru_cache(maxsize=64)
def _quantiles(false_alarm: float, max_dof: int) -> np.ndarray:
    dof = np.arange(max_dof + 1, dtype=np.float64)
    out = np.zeros(max_dof + 1)
    out[1:] = 0.5 * scipy.stats.chi2.isf(false_alarm, dof[1:])
    out.setflags(write=False)
    return out


def threshold_factor(samples: np.ndarray, paths: int, false_alarm: float) -> np.ndarray:
    """``eps0(k) / sigma^2`` for pixels with ``samples`` used samples.

    Parameters
    ----------
    samples : (A,) int ndarray
        Samples N used per pixel.
    paths : int
        Number of fitted paths k.
    false_alarm : float
        In (0, 1).

    Returns
    -------
    factor : (A,) float64 ndarray
        0 where ``2N - 3k < 1`` (no degrees of freedom left).
    """
    samples = np.asarray(samples, dtype=np.int64)
    dof = 2 * samples - 3 * paths
    table = _quantiles(float(false_alarm), int(max(2 * samples.max(initial=1), 1)))
    return np.where(dof >= 1, table[np.clip(dof, 0, table.size - 1)], 0.0)


def sigma2_from_residual(residual: np.ndarray, samples: np.ndarray, paths: np.ndarray) -> np.ndarray:
    """Per-pixel noise power from the residual of a ``paths``-path fit.

    ``sigma^2 = residual / (N - 1.5 k)``: unbiased when the fitted model is the
    true one (the residual has ``2N - 3k`` real degrees of freedom of variance
    ``sigma^2 / 2``).

    Parameters
    ----------
    residual : (A,) float64 ndarray
    samples : (A,) int ndarray
    paths : (A,) int ndarray

    Returns
    -------
    sigma2 : (A,) float64 ndarray
        >= 0.
    """
    dof = np.maximum(np.asarray(samples) - 1.5 * np.asarray(paths), 0.5)
    sigma2: NDArray[np.float64] = np.maximum(np.asarray(residual, dtype=np.float64), 0.0) / dof
    return sigma2


def whiteness_threshold(
    samples: np.ndarray, paths: int, points: int, false_alarm: float
) -> np.ndarray:
    """Largest ``peak / sigma_hat^2`` of a white residual (unknown noise level).

    ``peak`` is the largest of ``points`` periodogram values of a k-path
    residual divided by the samples used, ``sigma_hat^2 = residual / (N - 1.5 k)``
    with ``d = 2N - 3k`` degrees of freedom.  For white noise each value is
    ``sigma^2 Exp(1)`` at most, so by the union bound over the points

    .. math::

        P(\\mathrm{peak} / \\hat\\sigma^2 > u) \\le L\\, E[e^{-u \\chi^2_d / d}]
        = L (1 + 2u/d)^{-d/2},

    and ``u = d/2 ((L / p_fa)^{2/d} - 1)`` keeps the probability of a spurious
    path below ``p_fa`` (Fisher's g-test, with the estimated noise's own spread).

    Parameters
    ----------
    samples : (A,) int ndarray
        Samples N used per pixel.
    paths : int
        k, paths fitted.
    points : int
        L, periodogram points searched.
    false_alarm : float

    Returns
    -------
    u : (A,) float64 ndarray
        inf where ``d < 2`` (nothing to judge the noise by).
    """
    d = 2.0 * np.asarray(samples, dtype=np.float64) - 3.0 * paths
    safe = np.maximum(d, 2.0)
    u = 0.5 * safe * np.expm1((2.0 / safe) * np.log(points / false_alarm))
    return np.where(d >= 2.0, u, np.inf)


def within_noise_ahead(
    previous: np.ndarray,
    residual: np.ndarray,
    samples: np.ndarray,
    paths: int,
    false_alarm: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Unknown noise: is the ``(paths - 1)``-path fit within the noise that the
    ``paths``-path fit leaves?

    Parameters
    ----------
    previous : (A,) float64 ndarray
        Residual energy of the ``paths - 1``-path fit (``||z||^2`` for 0 paths).
    residual : (A,) float64 ndarray
        Residual energy of the ``paths``-path fit.
    samples : (A,) int ndarray
        Samples used per pixel.
    paths : int
        k >= 1.
    false_alarm : float

    Returns
    -------
    enough : (A,) bool ndarray
        ``previous <= sigma2 * eps0(k - 1) / sigma^2``.
    sigma2 : (A,) float64 ndarray
        ``sigma2_from_residual(residual, samples, paths)``.

    Notes
    -----
    This is a likelihood-ratio test of k - 1 against k paths with the noise
    judged from the larger fit, one stage ahead: a pixel never fits more than one
    path beyond the order it reports, whatever ``max_components`` is.  Judging
    the noise from a fit of many more paths than the scene holds would shrink it
    (each extra path takes the largest noise peak), and the count would grow with
    ``max_components``.
    """
    sigma2 = sigma2_from_residual(residual, samples, np.full(np.shape(residual), paths))
    limit = sigma2 * threshold_factor(samples, paths - 1, false_alarm)
    return np.asarray(previous) <= limit, sigma2
