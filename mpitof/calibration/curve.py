"""The shape of a response h(f): its smooth amplitude and its constant delay.

Pure functions of the frequencies and h: an even polynomial fit of ``|h|`` in ``f``
(:func:`smooth_amplitude`, :func:`dc_amplitude`) and the fit of the phase of h to a
constant delay (:func:`fit_delay`, searched over :func:`delay_range_m`).
"""

from __future__ import annotations

import math

import numpy as np

from mpitof.constants import SPEED_OF_LIGHT_M_S


def amplitude_basis(f: np.ndarray) -> np.ndarray:
    """(F, J) even polynomial basis 1, x^2, x^4, ... in x = f / max(f)."""
    x = f / np.max(f)
    terms = int(min(4, max(1, (f.size - 1) // 3)))
    return np.stack([x ** (2 * j) for j in range(terms)], axis=1)


def smooth_amplitude(f: np.ndarray, magnitude: np.ndarray) -> np.ndarray:
    basis = amplitude_basis(f)
    coef, *_ = np.linalg.lstsq(basis, magnitude, rcond=None)
    return basis @ coef


def dc_amplitude(f: np.ndarray, magnitude: np.ndarray) -> float:
    """|h| extrapolated to f = 0 by the even polynomial fit (> 0)."""
    basis = amplitude_basis(f)
    coef, *_ = np.linalg.lstsq(basis, magnitude, rcond=None)
    value = float(coef[0])
    if not value > 0.0:  # a fit this poor fails the ripple check anyway
        value = float(np.max(magnitude))
    return value


def delay_range_m(f: np.ndarray) -> float:
    """Unambiguous delay range c / (2 df) of the sweep, df its smallest spacing."""
    steps = np.diff(np.sort(f))
    steps = steps[steps > 0]
    step = float(np.min(steps)) if steps.size else float(np.min(f))
    return SPEED_OF_LIGHT_M_S / (2.0 * step)


def fit_delay(
    f: np.ndarray, h: np.ndarray, *, search_m: float | None
) -> tuple[float, float, np.ndarray]:
    """Fit ``angle(h) = offset + 4 pi f delay / c``; return (delay_m, offset_rad, departure).

    With ``search_m`` the delay is first searched over [0, search_m); without it
    the start is 0 (for ratios of responses that are nearly equal).
    """
    k = 4.0 * math.pi / SPEED_OF_LIGHT_M_S
    unit = h / np.abs(h)
    start = 0.0
    if search_m is not None:
        step = 0.25 / (k * float(np.max(f)))  # phase steps of <= 0.25 rad at the top frequency
        grid = np.arange(0.0, search_m, step)
        scores = np.abs(np.exp(-1j * k * np.outer(grid, f)) @ unit)
        start = float(grid[int(np.argmax(scores))])
    delay = start
    offset = 0.0
    for _ in range(3):
        rest = unit * np.exp(-1j * k * delay * f)
        offset0 = float(np.angle(np.sum(rest)))
        psi = np.angle(rest * np.exp(-1j * offset0))
        basis = np.stack([np.ones_like(f), k * f], axis=1)
        (d_offset, d_delay), *_ = np.linalg.lstsq(basis, psi, rcond=None)
        delay += float(d_delay)
        offset = offset0 + float(d_offset)
    departure = np.angle(unit * np.exp(-1j * (offset + k * delay * f)))
    offset = float(np.angle(np.exp(1j * offset)))
    return delay, offset, departure
