"""Fitting the rank-one model to each capture of a flat target, and pooling the captures.

:func:`fit_capture` turns one raw sweep into a :class:`~mpitof.calibration.response.CaptureFit`
(noise per pixel, SNR and single-path tests, alternating weighted least squares);
:func:`combine_fits` checks that the captures agree, pools them and checks that the
result looks like one camera's response.  The model and the tests are stated in
:func:`mpitof.calibration.estimate.estimate_response`.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import special

from mpitof.calibration.curve import dc_amplitude, delay_range_m, fit_delay, smooth_amplitude
from mpitof.calibration.response import CaptureFit, EstimationSettings, ResponseEstimate
from mpitof.constants import SPEED_OF_LIGHT_M_S
from mpitof.errors import CalibrationError
from mpitof.solver import phasors

#: Full scale of the 16-bit ADC; a bucket at full scale (or at 0) is clipped.
_ADC_FULL_SCALE = 65535
#: Power iterations of the starting point of the rank-one fit.
_POWER_ITERATIONS = 4


def _phasors_and_noise(raw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(P, F) complex phasors, (P,) noise variance E|n|^2 and (P,) clipped flags."""
    f_count, _, height, width = raw.shape
    z = np.asarray(phasors(raw), dtype=np.complex128).reshape(height * width, f_count)
    m = raw.astype(np.float64)
    common = (m[:, 0] + m[:, 2]) - (m[:, 1] + m[:, 3])  # (F, H, W), zero mean
    noise_var = np.var(common, axis=0, ddof=1).reshape(-1)
    clipped = ((raw >= _ADC_FULL_SCALE) | (raw <= 0)).any(axis=(0, 1)).reshape(-1)
    return z, noise_var, clipped


def fit_capture(
    raw: np.ndarray, f: np.ndarray, distance_m: float, s: EstimationSettings
) -> CaptureFit:
    """Fit one capture ``raw`` (F, 4, H, W) of the target at ``distance_m``."""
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
    scale = dc_amplitude(f, np.abs(h)) / rotation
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


def combine_fits(fits: list[CaptureFit], f: np.ndarray, s: EstimationSettings) -> ResponseEstimate:
    """Check that the captures agree, pool them, and check the pooled response."""
    mismatch = None
    if len(fits) > 1:
        reference = fits[0]
        worst = 0.0
        for fit in fits[1:]:
            delay, _, _ = fit_delay(f, fit.response / reference.response, search_m=None)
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
    h = sum(w * fit.response for w, fit in zip(info, fits, strict=False)) / info.sum()
    h = h / dc_amplitude(f, np.abs(h))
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
    delay, offset, departure = fit_delay(f, h, search_m=delay_range_m(f))
    smooth = smooth_amplitude(f, magnitude)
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
