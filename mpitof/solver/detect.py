"""Coarse detection of the strongest path in a residual, by a zero-padded FFT.

On the nominal grid ``n = n_min + g m`` a path at phase ``theta`` contributes
``exp(1j n_min theta) exp(1j m phi)`` with ``phi = g theta``, so the zero-padded
FFT over the grid places ``m`` peaks near ``phi``.  The peak of ``|X|`` is refined
by a parabola through it and its two neighbours; the joint refinement
(:mod:`mpitof.solver.refine`) takes it from there.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.fft
from numpy.typing import NDArray

from mpitof.solver.model import SweepModel

#: FFT points per grid place (about 4N points, as in the literature).
OVERSAMPLING = 2


def fft_length(span: int, oversampling: int = OVERSAMPLING) -> int:
    """A fast FFT length of at least ``oversampling * span`` points."""
    return int(scipy.fft.next_fast_len(max(oversampling * span, 8)))


def strongest_peak(
    model: SweepModel, residual: np.ndarray, *, oversampling: int = OVERSAMPLING
) -> np.ndarray:
    """Phase ``theta`` of the strongest path left in each pixel's residual.

    Parameters
    ----------
    model : SweepModel
    residual : (width, A) complex128 ndarray
        Residual phasors on the grid places (zero where unused).
    oversampling : int, optional
        FFT points per grid place.

    Returns
    -------
    theta : (A,) float64 ndarray
        In ``[0, 2 pi / g)``.
    """
    power = _periodogram(model, residual, oversampling)  # (A, length)
    length = power.shape[1]
    peak = np.argmax(power, axis=1)
    rix = np.arange(power.shape[0])
    left = np.sqrt(power[rix, (peak - 1) % length])
    mid = np.sqrt(power[rix, peak])
    right = np.sqrt(power[rix, (peak + 1) % length])
    curv = left - 2.0 * mid + right
    # The parabola's vertex where it opens downwards; a flat or upward top
    # (ties, a zero residual) stays on the peak bin.
    down = curv < 0.0
    offset = np.where(down, 0.5 * (left - right) / np.where(down, curv, -1.0), 0.0)
    offset = np.clip(offset, -0.5, 0.5)
    phi = (2.0 * math.pi / length) * (peak + offset)
    theta: NDArray[np.float64] = np.mod(phi, 2.0 * math.pi) / model.grid.step
    return theta


def peak_power(model: SweepModel, residual: np.ndarray, *, oversampling: int = OVERSAMPLING) -> np.ndarray:
    """Largest periodogram value ``max_phi |sum_m r_m exp(-1j m phi)|^2`` per pixel.

    Parameters
    ----------
    model : SweepModel
    residual : (width, A) complex128 ndarray
        Whitened residual on the grid places (zero where unused).
    oversampling : int, optional
        FFT points per grid place.

    Returns
    -------
    power : (A,) float64 ndarray
        Over the :func:`fft_length` points of the zero-padded FFT; for white noise
        of power sigma^2 on N samples each point has mean ``N sigma^2``.
    """
    power: NDArray[np.float64] = _periodogram(model, residual, oversampling).max(axis=1, initial=0.0)
    return power


def _periodogram(model: SweepModel, residual: np.ndarray, oversampling: int) -> np.ndarray:
    """``|FFT|^2`` of each pixel's residual over the grid places, zero-padded to
    :func:`fft_length`: (A, length) float64."""
    span = model.grid.span
    rows = np.ascontiguousarray(residual[:span].T)  # (A, span)
    spec = scipy.fft.fft(rows, n=fft_length(span, oversampling), axis=1)
    power: NDArray[np.float64] = spec.real**2
    power += spec.imag**2
    return power
