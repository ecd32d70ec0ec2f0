"""Robust estimation of the camera's response h(f) from sweeps of a flat target.

A flat, opaque target at a known distance ``d`` shows every pixel one path, so each
pixel's phasor is its own reflectance times the one response every pixel shares:

.. math::

    z_p(f) = a_p\\, h(f)\\, e^{+j 4\\pi f d / c} + n_p(f),
    \\qquad \\mathrm E|n_p(f)|^2 = s_p^2 .

Removing the known path leaves a rank-one matrix ``Y[p, f] = a_p h(f)``.  The
estimator fits it by alternating weighted least squares and rejects, at each pass,
the pixels whose residual is too large for noise alone (edges, mixed pixels, a
second surface), then checks that what is left looks like one camera's response,
not like several paths.  See :func:`estimate_response`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from mpitof.calibration.fit import combine_fits, fit_capture
from mpitof.calibration.response import CaptureFit, EstimationSettings, ResponseEstimate
from mpitof.constants import BUCKETS
from mpitof.errors import CalibrationError

__all__ = [
    "MAX_TARGET_DISTANCE_M",
    "MIN_FREQUENCIES",
    "CaptureFit",
    "EstimationSettings",
    "ResponseEstimate",
    "estimate_response",
]

#: Most distance, metres, that a calibration target may stand at.
MAX_TARGET_DISTANCE_M = 1000.0
#: Fewest frequencies a calibration sweep needs (a rank-one fit and its residual test).
MIN_FREQUENCIES = 4


def estimate_response(
    raw: np.ndarray | Sequence[np.ndarray],
    frequency_hz: np.ndarray,
    distance_m: float | Sequence[float],
    *,
    settings: EstimationSettings | None = None,
) -> ResponseEstimate:
    """Estimate the per-frequency response h(f) from sweeps of a flat target.

    Parameters
    ----------
    raw : (F, 4, H, W) integer ndarray, or a sequence of them
        Raw 4-bucket counts of one sweep of a flat target, or of several sweeps of
        it at different distances (same frequencies, same frame size).
    frequency_hz : (F,) float ndarray
        Frequencies of the sweep (read back from the board), Hz, all > 0.
    distance_m : float or sequence of float
        Distance of the target in each sweep, metres, in (0, 1000].
    settings : EstimationSettings, optional
        Limits of the fit; the defaults suit the PMD19k-2 at 47 ms.

    Returns
    -------
    ResponseEstimate

    Raises
    ------
    CalibrationError
        For malformed input (shapes, dtypes, distances, fewer than 4 frequencies),
        and when the target cannot calibrate: too dark (too few pixels over the
        SNR limit, or h known worse than ``max_phase_std_rad``), not flat (too few
        pixels fit one path, or h ripples like a sum of paths), or two distances
        that disagree.  The message says which and by how much.

    Notes
    -----
    Each capture ``i`` at distance ``d_i`` gives ``Y_p(f) = z_p(f) exp(-j 4 pi f d_i
    / c) = a_p h(f) + n_p(f)``, with ``z = (m0 - m2) + j (m3 - m1)`` (paper eq. 4).

    *Noise, model-free.*  ``e = (m0 + m2) - (m1 + m3)`` has zero mean and, the four
    buckets being independent, the variance ``var(m0) + ... + var(m3) = E|n|^2``
    of the phasor noise.  Its sample variance over the frequencies gives each
    pixel's ``s_p^2`` without any model of the sensor.

    *Fit.*  Started from a few power iterations towards the dominant right singular
    vector of the noise-weighted ``Y`` (from the rows aligned on their first
    sample), the fit alternates ``a_p = Y_p h^H / |h|^2`` and ``h = sum_p conj(a_p) Y_p /
    s_p^2 / sum_p |a_p|^2 / s_p^2`` (maximum likelihood for Gaussian noise) over
    the accepted pixels.  A pixel is accepted when its SNR passes
    ``min_pixel_snr_db`` and ``t_p = |Y_p - a_p h|^2 / ((F - 1) s_p^2)``, which for
    a single-path pixel follows an F-distribution with ``(2(F-1), F-1)`` degrees of
    freedom, stays under its ``1 - outlier_false_alarm`` quantile.  While fewer
    than a quarter of the lit pixels pass, ``h`` is refitted on the quarter with the
    smallest ``t_p`` (least trimmed squares), so the largest single-path group wins.

    *Normalisation.*  The scale shared by ``a`` and ``h`` is fixed so that the
    weighted mean of ``a_p`` is real and positive (a reflectance has no phase) and
    an even polynomial fit of ``|h|`` extrapolates to 1 at ``f = 0``.

    *Checks.*  ``var(h(f)) = 1 / sum_p |a_p|^2 / s_p^2`` gives the phase
    uncertainty.  The phase of ``h`` is split into a constant delay (a line in
    ``f``, found by a search over delays then a weighted least-squares fit) and
    per-frequency terms.  A sum of paths at different depths makes ``h`` ripple in
    amplitude and bend away from a line in phase, which the ripple and departure
    limits catch when one surface dominates the view.  With two or more
    distances, each capture's own ``h`` must agree with the first within
    ``max_distance_mismatch_m`` of delay; the captures are then pooled.
    """
    settings = settings or EstimationSettings()
    raws, distances = _check_inputs(raw, frequency_hz, distance_m)
    f = np.asarray(frequency_hz, dtype=np.float64)
    fits = [fit_capture(r, f, d, settings) for r, d in zip(raws, distances, strict=False)]
    return combine_fits(fits, f, settings)


def _check_inputs(
    raw: np.ndarray | Sequence[np.ndarray],
    frequency_hz: np.ndarray,
    distance_m: float | Sequence[float],
) -> tuple[list[np.ndarray], list[float]]:
    raws = [raw] if isinstance(raw, np.ndarray) else list(raw)
    if isinstance(distance_m, (int, float, np.integer, np.floating)) and not isinstance(distance_m, bool):
        distances = [float(distance_m)]
    else:
        distances = [float(d) for d in distance_m]  # type: ignore[union-attr]
    if not raws:
        raise CalibrationError("no calibration sweep given")
    if len(raws) != len(distances):
        raise CalibrationError(
            f"{len(raws)} sweep(s) but {len(distances)} distance(s); give one distance per sweep"
        )
    for d in distances:
        if not (math.isfinite(d) and 0.0 < d <= MAX_TARGET_DISTANCE_M):
            raise CalibrationError(
                f"target distance {d!r} m is outside the allowed range (0, {MAX_TARGET_DISTANCE_M:g}] m"
            )
    if len(set(distances)) != len(distances):
        raise CalibrationError(f"the distances {distances} repeat; each sweep needs its own distance")
    f = np.asarray(frequency_hz)
    if f.ndim != 1 or not np.issubdtype(f.dtype, np.number) or np.iscomplexobj(f):
        raise CalibrationError(f"frequency_hz must be a 1-D real array, got shape {f.shape}, dtype {f.dtype}")
    if f.size < MIN_FREQUENCIES:
        raise CalibrationError(
            f"a calibration needs at least {MIN_FREQUENCIES} frequencies, got {f.size}"
        )
    if not np.all(np.isfinite(f)) or np.any(f <= 0):
        raise CalibrationError("frequency_hz must be finite and > 0 Hz")
    first_shape = None
    for i, r in enumerate(raws):
        r = np.asarray(r)
        if r.ndim != 4 or r.shape[1] != BUCKETS:
            raise CalibrationError(
                f"calibration sweep {i + 1}: raw must have shape (F, {BUCKETS}, H, W), got {r.shape}"
            )
        if r.shape[0] != f.size:
            raise CalibrationError(
                f"calibration sweep {i + 1}: {r.shape[0]} frames but {f.size} frequencies"
            )
        if not np.issubdtype(r.dtype, np.integer):
            raise CalibrationError(
                f"calibration sweep {i + 1}: raw must hold integer ADC counts, got dtype {r.dtype}"
            )
        if first_shape is None:
            first_shape = r.shape
        elif r.shape != first_shape:
            raise CalibrationError(
                f"calibration sweep {i + 1} has shape {r.shape}, the first has {first_shape}"
            )
        raws[i] = r
    return raws, distances
