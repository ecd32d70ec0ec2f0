"""The drift of the board's delay with its temperature, from a phase-step sweep.

The delay of the whole board grows by ``alpha`` metres of path per degree: a frame
taken at temperature ``T`` sees every path ``alpha (T - T_cal)`` longer, which
turns order ``s`` of the correlation by ``s w alpha (T - T_cal)``, exactly as a
phase shift of ``w alpha (T - T_cal)`` would (``w = 4 pi f / c``).  The fit of
the orders at one frequency (:mod:`mpitof.calibration.harmonics`) is linear for a
given ``alpha``, so the residual left over every frequency, a function of
``alpha`` alone, is minimised by :func:`fit_thermal_coefficient`.  It needs the
frames of one frequency to span a temperature range (the monitor frames of
:func:`~mpitof.calibration.phasestep.capture_phase_steps` do: one frequency over
the whole capture); a constant temperature per frequency only moves the response.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from mpitof.calibration.harmonics import design

#: Least temperature span, degrees, of one frequency's frames for alpha to be measured.
MIN_TEMPERATURE_SPAN_C = 0.5
#: Most rounds of the parabolic search.
_MAX_ROUNDS = 8


@dataclasses.dataclass(frozen=True)
class FrequencyGroup:
    """What the thermal fit needs of the frames of one frequency.

    Attributes
    ----------
    w : float
        ``4 pi f / c``, rad per metre of path.
    shift_rad : (K,) float64 ndarray
        Applied shifts.
    temperature_c : (K,) float64 ndarray
        Frame temperatures.
    orders : (S,) int64 ndarray
        Orders fitted.
    gram : (K, K) complex128 ndarray
        ``Z Z^H`` of the frames' phasors over the used pixels.
    """

    w: float
    shift_rad: np.ndarray
    temperature_c: np.ndarray
    orders: np.ndarray
    gram: np.ndarray


@dataclasses.dataclass(frozen=True)
class ThermalFit:
    """The temperature coefficient of the delay.

    Attributes
    ----------
    coefficient_m_per_c : float
        ``alpha``, metres of path per degree Celsius; 0 when not measured.
    coefficient_std_m_per_c : float
        Its one-sigma uncertainty (NaN when not measured).
    reference_c : float
        ``T_cal``, the temperature the response and the maps refer to.
    span_c : float
        Widest temperature span of one frequency's frames.
    measured : bool
        False when ``span_c`` is under :data:`MIN_TEMPERATURE_SPAN_C` (or the
        temperatures are unknown): then ``alpha`` is 0 and "not measured".
    """

    coefficient_m_per_c: float
    coefficient_std_m_per_c: float
    reference_c: float
    span_c: float
    measured: bool


def effective_shift(shift_rad: np.ndarray, temperature_c: np.ndarray, w: float, alpha: float, reference_c: float) -> np.ndarray:
    """Shifts plus the thermal delay: ``phi + w alpha (T - T_cal)`` (NaN T counts as T_cal)."""
    if alpha == 0.0:
        return shift_rad
    dt = np.nan_to_num(temperature_c - reference_c, nan=0.0)
    return shift_rad + w * alpha * dt


def residual_cost(groups: list[FrequencyGroup], alpha: float, reference_c: float) -> float:
    """``sum_f |Z - A X|^2`` after the least-squares fit of every frequency's orders."""
    total = 0.0
    for g in groups:
        a = design(effective_shift(g.shift_rad, g.temperature_c, g.w, alpha, reference_c), g.orders)
        projection = a @ np.linalg.pinv(a)
        total += float(np.trace(g.gram).real - np.sum(projection * g.gram.T).real)
    return total


def fit_thermal_coefficient(
    groups: list[FrequencyGroup],
    reference_c: float,
    *,
    noise_var: float,
    min_span_c: float = MIN_TEMPERATURE_SPAN_C,
) -> ThermalFit:
    """Fit ``alpha`` by minimising the residual of every frequency's orders.

    Parameters
    ----------
    groups : list of FrequencyGroup
    reference_c : float
        ``T_cal``.
    noise_var : float
        ``E|n|^2`` of one frame's phasor (pooled), for the uncertainty.
    min_span_c : float, optional
        Least span for a measurement (default 0.5 degrees).

    Returns
    -------
    ThermalFit

    Notes
    -----
    For a small change of ``alpha`` the residual is quadratic in it, so three
    evaluations give its minimum (the parabola's vertex); rounds about the vertex,
    narrower each time, go on until the move is under 1 % of the uncertainty.  With ``cost'' = 2 J^H J`` the
    one-sigma uncertainty is ``sqrt(E|n|^2 / cost'')``.
    """
    spans = [
        float(np.nanmax(g.temperature_c) - np.nanmin(g.temperature_c))
        for g in groups
        if np.isfinite(g.temperature_c).sum() >= 2
    ]
    span = max(spans) if spans else 0.0
    if not (math.isfinite(reference_c) and span >= min_span_c):
        return ThermalFit(0.0, math.nan, reference_c, span, False)
    w_max = max(g.w for g in groups)
    step = 0.02 / (w_max * span)  # at most 20 mrad of phase over the span
    alpha = 0.0
    curvature = math.nan
    for _ in range(_MAX_ROUNDS):
        c0, cm, cp = (residual_cost(groups, alpha + d, reference_c) for d in (0.0, -step, step))
        curvature = (cp + cm - 2.0 * c0) / step**2
        if not curvature > 0.0:
            break
        move = float(np.clip(-0.5 * (cp - cm) / step / curvature, -20 * step, 20 * step))
        alpha += move
        std = math.sqrt(noise_var / curvature)
        if abs(move) < 0.01 * std:
            break
        # The next parabola about the new point, as wide as the move and a few sigma.
        step = max(2.0 * abs(move), 3.0 * std)
    std = math.sqrt(noise_var / curvature) if curvature > 0.0 else math.nan
    return ThermalFit(float(alpha), float(std), reference_c, span, True)
