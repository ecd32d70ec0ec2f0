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

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy import special

from mpitof.constants import BUCKETS, SPEED_OF_LIGHT_M_S
from mpitof.errors import CalibrationError
from mpitof.solver import phasors

#: Full scale of the 16-bit ADC; a bucket at full scale (or at 0) is clipped.
_ADC_FULL_SCALE = 65535
#: Most distance, metres, that a calibration target may stand at.
MAX_TARGET_DISTANCE_M = 1000.0
#: Fewest frequencies a calibration sweep needs (a rank-one fit and its residual test).
MIN_FREQUENCIES = 4
#: Power iterations of the starting point of the rank-one fit.
_POWER_ITERATIONS = 4


class EstimationSettings(BaseModel):
    """Limits that decide which pixels enter the fit and whether a target is usable."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    min_pixel_snr_db: float = Field(10.0, ge=-10.0, le=60.0)
    """Per-frequency SNR ``|a h|^2 / E|n|^2`` a pixel needs to enter the fit, dB."""
    min_pixels: int = Field(100, ge=1, le=10_000_000)
    """Fewest pixels that must pass the SNR test and the single-path test."""
    min_single_path_fraction: float = Field(0.5, gt=0.0, le=1.0)
    """Fraction of the lit pixels that must fit one path with the shared response."""
    outlier_false_alarm: float = Field(1e-3, gt=0.0, lt=0.5)
    """Probability that the single-path test rejects a pixel that is only noisy."""
    max_phase_std_rad: float = Field(1e-3, gt=0.0, le=1.0)
    """Largest rms (over frequencies) statistical phase uncertainty of h, radians."""
    max_amplitude_ripple: float = Field(0.05, gt=0.0, le=1.0)
    """Largest rms relative departure of |h| from a smooth curve in f."""
    max_phase_departure_rad: float = Field(0.2, gt=0.0, le=math.pi)
    """Largest rms departure of the phase of h from a constant delay, radians."""
    max_distance_mismatch_m: float = Field(0.01, gt=0.0, le=10.0)
    """Largest delay, metres, between the responses measured at two distances."""
    iterations: int = Field(10, ge=1, le=100)
    """Most passes of fit-and-reject."""


@dataclasses.dataclass(frozen=True)
class CaptureFit:
    """What the fit made of one capture of the flat target.

    Attributes
    ----------
    distance_m : float
        The stated distance of the target.
    used : (H, W) bool ndarray
        Pixels that entered the final fit.
    lit_pixels, used_pixels : int
        Pixels over the SNR limit, and those of them that also fit one path.
    saturated_pixels : int
        Pixels left out because a bucket was clipped at 0 or full scale.
    median_snr_db : float
        Median per-frequency SNR of the lit pixels, dB (NaN when none is lit).
    response : (F,) complex128 ndarray
        The response estimated from this capture alone (same normalisation as
        :attr:`ResponseEstimate.response`).
    information : float
        ``sum_p |a_p|^2 / s_p^2`` over the used pixels: the inverse complex variance
        of each element of ``response``.
    residual_phase_rad : (F,) float64 ndarray
        Rms over the used pixels of each pixel's phase error after calibration.
    """

    distance_m: float
    used: np.ndarray
    lit_pixels: int
    used_pixels: int
    saturated_pixels: int
    median_snr_db: float
    response: np.ndarray
    information: float
    residual_phase_rad: np.ndarray


@dataclasses.dataclass(frozen=True)
class ResponseEstimate:
    """The camera's complex response h(f) and how well it is known.

    Attributes
    ----------
    frequency_hz : (F,) float64 ndarray
        Frequencies of the sweep, Hz.
    response : (F,) complex128 ndarray
        ``h(f)``: the solver divides every phasor by it.  Its phase holds every
        delay of the system; its amplitude is the contrast relative to zero
        frequency (an even polynomial fit of ``|h|`` in ``f`` extrapolates to 1).
    phase_std_rad : (F,) float64 ndarray
        One-sigma statistical uncertainty of the phase of ``response``.
    amplitude_std : (F,) float64 ndarray
        One-sigma relative uncertainty of ``|response|``.
    residual_phase_rad : (F,) float64 ndarray
        Rms over the used pixels of a pixel's phase error left after calibration
        (noise of one pixel at one frequency, pooled over the captures).
    delay_m : float
        The constant delay of the system as a path length: the slope of the phase
        of h, ``phase = phase_offset_rad + 4 pi f delay_m / c`` (the paper's
        18.56 m offset).
    phase_offset_rad : float
        The frequency-independent phase of that line.
    phase_departure_rad : (F,) float64 ndarray
        Per-frequency phase terms: the phase of h minus the constant-delay line
        (PLL errors and anything else that depends on the frequency alone).
    amplitude_ripple : float
        Rms relative departure of ``|h|`` from its smooth fit.
    captures : tuple of CaptureFit
        One per capture, in the order given.
    distance_mismatch_m : float or None
        With several captures, the largest delay between a capture's own response
        and the first one's (an error in the stated distances shows here); None
        with one capture.
    """

    frequency_hz: np.ndarray
    response: np.ndarray
    phase_std_rad: np.ndarray
    amplitude_std: np.ndarray
    residual_phase_rad: np.ndarray
    delay_m: float
    phase_offset_rad: float
    phase_departure_rad: np.ndarray
    amplitude_ripple: float
    captures: tuple[CaptureFit, ...]
    distance_mismatch_m: float | None

    @property
    def pixels_used(self) -> int:
        """Pixels that entered the fit, over every capture."""
        return sum(c.used_pixels for c in self.captures)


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
    fits = [_fit_capture(r, f, d, settings) for r, d in zip(raws, distances)]
    return _combine(fits, f, settings)


# --------------------------------------------------------------------------- checks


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


# --------------------------------------------------------------------------- one capture


def _phasors_and_noise(raw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(P, F) complex phasors, (P,) noise variance E|n|^2 and (P,) clipped flags."""
    f_count, _, height, width = raw.shape
    z = np.asarray(phasors(raw), dtype=np.complex128).reshape(height * width, f_count)
    m = raw.astype(np.float64)
    common = (m[:, 0] + m[:, 2]) - (m[:, 1] + m[:, 3])  # (F, H, W), zero mean
    noise_var = np.var(common, axis=0, ddof=1).reshape(-1)
    clipped = ((raw >= _ADC_FULL_SCALE) | (raw <= 0)).any(axis=(0, 1)).reshape(-1)
    return z, noise_var, clipped


def _fit_capture(
    raw: np.ndarray, f: np.ndarray, distance_m: float, s: EstimationSettings
) -> CaptureFit:
    z, noise_var, clipped = _phasors_and_noise(raw)
    height, width = raw.shape[2], raw.shape[3]
    f_count = f.size
    y = z * np.exp(-1j * (4.0 * math.pi / SPEED_OF_LIGHT_M_S) * distance_m * f)[None, :]
    usable = ~clipped & (noise_var > 0) & np.all(np.isfinite(y), axis=1)
    power = np.mean(np.abs(y) ** 2, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        snr = np.where(usable, power / np.where(usable, noise_var, 1.0) - 1.0, 0.0)
    lit = usable & (snr >= 10.0 ** (s.min_pixel_snr_db / 10.0))
    lit_count = int(lit.sum())
    where = f"the target at {distance_m:g} m"
    if lit_count < s.min_pixels and int(clipped.sum()) >= s.min_pixels:
        raise CalibrationError(
            f"{where} saturates: {int(clipped.sum())} of {clipped.size} pixels have a bucket clipped "
            f"at 0 or {_ADC_FULL_SCALE} counts and only {lit_count} others are usable, "
            f"{s.min_pixels} are needed; shorten the integration time or use a darker target"
        )
    if lit_count < s.min_pixels:
        best = 10.0 * math.log10(max(float(np.percentile(snr[usable], 90)), 1e-12)) if usable.any() else float("nan")
        raise CalibrationError(
            f"{where} is too dark to fit: {lit_count} pixel(s) reach the "
            f"{s.min_pixel_snr_db:g} dB per-frequency SNR a pixel needs, {s.min_pixels} are needed "
            f"(90th percentile SNR {best:.1f} dB); use a brighter or closer target or a longer "
            "integration time"
        )
    median_snr_db = 10.0 * math.log10(float(np.median(snr[lit])))
    weight = np.zeros_like(noise_var)
    weight[lit] = 1.0 / noise_var[lit]
    # The 1 - false_alarm quantile of the F(2(F-1), F-1) distribution.
    threshold = float(special.fdtri(2 * (f_count - 1), f_count - 1, 1.0 - s.outlier_false_alarm))

    # Start: power iterations towards the dominant right singular vector of the
    # noise-weighted lit rows, from the rows aligned on their first sample.  (Matrix-
    # vector products only: cheap and free of BLAS threading costs.)
    yl = y[lit]
    wl = weight[lit]
    first = yl[:, 0]
    h = (wl * np.conj(first) / np.maximum(np.abs(first), 1e-300)) @ yl
    for _ in range(_POWER_ITERATIONS):
        a = yl @ h.conj()
        h = (wl * a.conj()) @ yl
        h = h / np.linalg.norm(h)
    core = max(min(s.min_pixels, lit_count), lit_count // 4)
    accepted = lit
    working = lit
    for _ in range(s.iterations):
        a = (y @ h.conj()) / np.vdot(h, h).real
        residual = np.sum(np.abs(y - a[:, None] * h[None, :]) ** 2, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(lit, residual / ((f_count - 1) * np.where(lit, noise_var, 1.0)), np.inf)
        accepted = t <= threshold
        chosen = accepted
        if accepted.sum() < core:
            # Too few fit yet (a poor start on a mixed view): refit on the quarter
            # that fits best, as least trimmed squares does, so that the largest
            # single-path group takes over the fit.
            chosen = np.zeros_like(lit)
            chosen[np.argpartition(t, core - 1)[:core]] = True
        if np.array_equal(chosen, working):
            break
        working = chosen
        wa = weight[working] * a[working].conj()
        h = (wa @ y[working]) / np.sum(weight[working] * np.abs(a[working]) ** 2)
    used_count = int(accepted.sum())
    fraction = used_count / lit_count
    if used_count < s.min_pixels or fraction < s.min_single_path_fraction:
        raise CalibrationError(
            f"{where} is not a single flat surface: only {used_count} of the {lit_count} lit pixels "
            f"({100 * fraction:.0f}%) fit one path with a shared response, "
            f"{100 * s.min_single_path_fraction:.0f}% and at least {s.min_pixels} are needed; "
            "use a flat opaque target that fills the view, with nothing in front of it"
        )
    a = (y @ h.conj()) / np.vdot(h, h).real
    # Scale shared by a and h: the mean reflectance is real and positive, |h(0)| = 1.
    rotation = np.exp(1j * np.angle(np.sum(weight[accepted] * a[accepted])))
    scale = _dc_amplitude(f, np.abs(h)) / rotation
    h = h / scale
    a = a * scale
    information = float(np.sum(weight[accepted] * np.abs(a[accepted]) ** 2))
    error = np.angle(y[accepted] / (a[accepted, None] * h[None, :]))
    residual_phase = np.sqrt(np.mean(error**2, axis=0))
    return CaptureFit(
        distance_m=float(distance_m),
        used=accepted.reshape(height, width),
        lit_pixels=lit_count,
        used_pixels=used_count,
        saturated_pixels=int(clipped.sum()),
        median_snr_db=median_snr_db,
        response=h,
        information=information,
        residual_phase_rad=residual_phase,
    )


# --------------------------------------------------------------------------- pooling, checks


def _combine(fits: list[CaptureFit], f: np.ndarray, s: EstimationSettings) -> ResponseEstimate:
    mismatch = None
    if len(fits) > 1:
        reference = fits[0]
        worst = 0.0
        for fit in fits[1:]:
            delay, _, _ = _fit_delay(f, fit.response / reference.response, search_m=None)
            if abs(delay) > abs(worst):
                worst = delay
            if abs(delay) > s.max_distance_mismatch_m:
                raise CalibrationError(
                    f"the sweeps at {reference.distance_m:g} m and {fit.distance_m:g} m disagree: "
                    f"their responses differ by a delay of {delay * 100:+.1f} cm "
                    f"(allowed {s.max_distance_mismatch_m * 100:g} cm); check the stated distances"
                )
        mismatch = worst
    info = np.array([fit.information for fit in fits])
    h = sum(w * fit.response for w, fit in zip(info, fits)) / info.sum()
    h = h / _dc_amplitude(f, np.abs(h))
    total = float(info.sum())
    magnitude = np.abs(h)
    phase_std = np.sqrt(0.5 / total) / magnitude
    rms_std = float(np.sqrt(np.mean(phase_std**2)))
    if rms_std > s.max_phase_std_rad:
        raise CalibrationError(
            f"the target is too dark to calibrate to {s.max_phase_std_rad * 1e3:g} mrad: the "
            f"response's phase would be known to {rms_std * 1e3:.2f} mrad rms; use a brighter or "
            "closer target, a longer integration time, or more pixels"
        )
    residual = np.sqrt(
        sum(fit.used_pixels * fit.residual_phase_rad**2 for fit in fits) / sum(fit.used_pixels for fit in fits)
    )
    delay, offset, departure = _fit_delay(f, h, search_m=_delay_range_m(f))
    smooth = _smooth_amplitude(f, magnitude)
    ripple = float(np.sqrt(np.mean((magnitude / smooth - 1.0) ** 2)))
    departure_rms = float(np.sqrt(np.mean(departure**2)))
    if ripple > s.max_amplitude_ripple or departure_rms > s.max_phase_departure_rad:
        raise CalibrationError(
            "the target is not a single flat surface: the fitted response ripples by "
            f"{100 * ripple:.0f}% in amplitude (allowed {100 * s.max_amplitude_ripple:g}%) and its "
            f"phase departs {departure_rms:.2f} rad rms from a constant delay (allowed "
            f"{s.max_phase_departure_rad:g} rad), as several paths at different depths make it; "
            "use a flat opaque target with nothing in front of it"
        )
    return ResponseEstimate(
        frequency_hz=f.copy(),
        response=h,
        phase_std_rad=phase_std,
        amplitude_std=np.sqrt(0.5 / total) / magnitude,
        residual_phase_rad=residual,
        delay_m=delay,
        phase_offset_rad=offset,
        phase_departure_rad=departure,
        amplitude_ripple=ripple,
        captures=tuple(fits),
        distance_mismatch_m=mismatch,
    )


def _amplitude_basis(f: np.ndarray) -> np.ndarray:
    """(F, J) even polynomial basis 1, x^2, x^4, ... in x = f / max(f)."""
    x = f / np.max(f)
    terms = int(min(4, max(1, (f.size - 1) // 3)))
    return np.stack([x ** (2 * j) for j in range(terms)], axis=1)


def _smooth_amplitude(f: np.ndarray, magnitude: np.ndarray) -> np.ndarray:
    basis = _amplitude_basis(f)
    coef, *_ = np.linalg.lstsq(basis, magnitude, rcond=None)
    return basis @ coef


def _dc_amplitude(f: np.ndarray, magnitude: np.ndarray) -> float:
    """|h| extrapolated to f = 0 by the even polynomial fit (> 0)."""
    basis = _amplitude_basis(f)
    coef, *_ = np.linalg.lstsq(basis, magnitude, rcond=None)
    value = float(coef[0])
    if not value > 0.0:  # a fit this poor fails the ripple check anyway
        value = float(np.max(magnitude))
    return value


def _delay_range_m(f: np.ndarray) -> float:
    """Unambiguous delay range c / (2 df) of the sweep, df its smallest spacing."""
    steps = np.diff(np.sort(f))
    steps = steps[steps > 0]
    step = float(np.min(steps)) if steps.size else float(np.min(f))
    return SPEED_OF_LIGHT_M_S / (2.0 * step)


def _fit_delay(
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
