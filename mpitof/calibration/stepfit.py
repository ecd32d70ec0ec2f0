"""A calibration from a phase-step sweep of the flat target: h(f), harmonics, maps, alpha.

:func:`estimate_phase_steps` turns :class:`~mpitof.calibration.phasestep.PhaseStepFrames`
into a :class:`PhaseStepEstimate`; :func:`calibrate_phase_steps` wraps it in a
:class:`~mpitof.calibration.model.Calibration` bound to the board.  The steps:

1. per frequency, the phasors over the shifts split into the orders 0 (the taps'
   leak), 1 (the fundamental) and the folded harmonics
   (:mod:`mpitof.calibration.harmonics`), after
2. the temperature coefficient is fitted on the residual of that split
   (:mod:`mpitof.calibration.thermal`), so every shift includes the thermal delay
   of its frame relative to ``T_cal``;
3. the ghost-free fundamental gives ``h(f)``, the gain and the delay map
   (:func:`~mpitof.calibration.pixelmaps.fit_delay_map`);
4. the harmonics relative to the fundamental, turned back by the pixel's own path,
   give ``b_i(f)``; the leak order and the dark frames give the leak map.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from mpitof import __version__
from mpitof.calibration.apply import sweep_identity
from mpitof.calibration.curve import delay_range_m, fit_delay, smooth_amplitude
from mpitof.calibration.harmonics import (
    MAX_HARMONIC,
    bucket_phasors,
    harmonic_coefficients,
    orders_for,
    separate_orders,
)
from mpitof.calibration.model import Calibration
from mpitof.calibration.phasestep import PhaseStepFrames
from mpitof.calibration.pixelmaps import PixelMaps, fit_delay_map, leak_coefficients, offset_map
from mpitof.calibration.response import EstimationSettings
from mpitof.calibration.thermal import (
    MIN_TEMPERATURE_SPAN_C,
    FrequencyGroup,
    ThermalFit,
    effective_shift,
    fit_thermal_coefficient,
)
from mpitof.capture.fileformat import now_iso
from mpitof.constants import SPEED_OF_LIGHT_M_S
from mpitof.errors import CalibrationError
from mpitof.solver.harmonics import Harmonics, signed_orders

#: Full scale of the 16-bit ADC; a bucket at full scale (or at 0) is clipped.
_ADC_FULL_SCALE = 65535
#: Counts above which an ADC is no longer taken to be linear (80 % of full scale): a
#: pixel with a bucket above it is left out, since a bend of the ADC makes
#: harmonics of its own.
NEAR_FULL_SCALE_COUNTS = 52_428
#: Per-frame SNR, dB, a pixel needs to enter the fit.
MIN_PIXEL_SNR_DB = 10.0
#: Fewest pixels the fit needs.
MIN_PIXELS = 16
#: Fraction of the lit pixels that must fit one path with the shared response.
MIN_SINGLE_PATH_FRACTION = 0.5
#: Fewest frequencies for the ripple test of h: the smooth curve it is measured
#: against has (F - 1) // 3 terms (at most 4), too few below 10 to follow the roll-off.
MIN_FREQUENCIES_FOR_RIPPLE = 10


@dataclasses.dataclass(frozen=True)
class PhaseStepEstimate:
    """What a phase-step sweep of the flat target measured.

    Attributes
    ----------
    frequency_index, frequency_hz : (F,) ndarray
        The frequencies, ascending.
    response : (F,) complex128 ndarray
        ``h(f)`` at ``T_cal`` (``|h|`` extrapolating to 1 at f = 0).
    phase_std_rad, amplitude_std, residual_phase_rad : (F,) float64 ndarray
        As for :class:`~mpitof.calibration.response.ResponseEstimate`.
    harmonics : Harmonics
        ``b_i(f)`` for the signed orders, in the h-normalised frame.
    maps : PixelMaps
    thermal : ThermalFit
    shifts : (F,) int64 ndarray
        Distinct shifts at each frequency.
    delay_m, phase_offset_rad, amplitude_ripple : float
    phase_departure_rad : (F,) float64 ndarray
    used_pixels, lit_pixels : int
    delay_std_m : float
        Median one-sigma uncertainty of the delay map.
    """

    frequency_index: np.ndarray
    frequency_hz: np.ndarray
    response: np.ndarray
    phase_std_rad: np.ndarray
    amplitude_std: np.ndarray
    residual_phase_rad: np.ndarray
    harmonics: Harmonics
    maps: PixelMaps
    thermal: ThermalFit
    shifts: np.ndarray
    delay_m: float
    phase_offset_rad: float
    phase_departure_rad: np.ndarray
    amplitude_ripple: float
    used_pixels: int
    lit_pixels: int
    delay_std_m: float


def _groups(frames: PhaseStepFrames) -> list[np.ndarray]:
    indices = np.unique(frames.frequency_index)
    return [np.flatnonzero(frames.frequency_index == n) for n in indices]


def estimate_phase_steps(
    frames: PhaseStepFrames,
    distance_m: float,
    *,
    max_harmonic: int = MAX_HARMONIC,
    min_temperature_span_c: float = MIN_TEMPERATURE_SPAN_C,
) -> PhaseStepEstimate:
    """Estimate response, harmonics, pixel maps and temperature coefficient.

    Parameters
    ----------
    frames : PhaseStepFrames
        The phase-step sweep of a flat opaque target filling the view.
    distance_m : float
        Its distance, metres, in (0, 1000].
    max_harmonic : int, optional
        Highest harmonic separated (default 15).
    min_temperature_span_c : float, optional
        Least temperature span of one frequency's frames for alpha (default 0.5).

    Returns
    -------
    PhaseStepEstimate

    Raises
    ------
    CalibrationError
        If the distance is out of range, a frequency has too few distinct shifts
        to separate the fundamental from the leak and a harmonic, too few pixels
        are lit and below :data:`NEAR_FULL_SCALE_COUNTS`, or under
        :data:`MIN_SINGLE_PATH_FRACTION` of the lit pixels fit one path with a shared
        response, or (with :data:`MIN_FREQUENCIES_FOR_RIPPLE` frequencies or more)
        ``h`` ripples or bends as a sum of paths makes it (the limits of
        :class:`~mpitof.calibration.response.EstimationSettings`): not a flat
        target.  The message says which.
    """
    if not (math.isfinite(distance_m) and 0.0 < distance_m <= 1000.0):
        raise CalibrationError(f"target distance {distance_m!r} m is outside the allowed range (0, 1000] m")
    height, width = frames.shape
    groups = _groups(frames)
    n_buckets = frames.n_buckets
    clipped = ((frames.raw > NEAR_FULL_SCALE_COUNTS) | (frames.raw <= 0)).any(axis=(0, 1)).reshape(-1)
    f = np.array([float(np.median(frames.frequency_hz[g])) for g in groups])
    w = 4.0 * math.pi * f / SPEED_OF_LIGHT_M_S
    index = np.array([int(frames.frequency_index[g[0]]) for g in groups], dtype=np.int64)
    shifts, orders = [], []
    for g, n in zip(groups, index, strict=True):
        distinct = np.unique(np.round(np.mod(frames.phase_shift_rad[g], 2 * math.pi), 9)).size
        if distinct < 4:
            raise CalibrationError(
                f"n={n}: {distinct} distinct phase shift(s); the orders 0, 1 and -3 need at least 4"
            )
        shifts.append(distinct)
        orders.append(orders_for(distinct, n_buckets, max_harmonic))
    finite_t = frames.temperature_c[np.isfinite(frames.temperature_c)]
    reference = float(np.median(finite_t)) if finite_t.size else math.nan

    def phasors(g: np.ndarray) -> np.ndarray:
        return bucket_phasors(frames.raw[g]).reshape(g.size, -1)

    # Pass 1: which pixels are lit (from a zero-alpha split), and the Gram matrices.
    power = np.zeros(height * width)
    noise = np.zeros(height * width)
    for g, o in zip(groups, orders, strict=True):
        x, v, _ = separate_orders(phasors(g), frames.phase_shift_rad[g], o)
        power += np.abs(x[1]) ** 2 / len(groups)
        noise += v / len(groups)
    with np.errstate(divide="ignore", invalid="ignore"):
        snr = np.where(noise > 0, power / noise, 0.0)
    lit = ~clipped & (snr >= 10.0 ** (MIN_PIXEL_SNR_DB / 10.0)) & np.isfinite(snr)
    if int(lit.sum()) < MIN_PIXELS and int(clipped.sum()) >= MIN_PIXELS:
        raise CalibrationError(
            f"the target at {distance_m:g} m saturates: {int(clipped.sum())} of {clipped.size} pixels have a "
            f"bucket above {NEAR_FULL_SCALE_COUNTS} counts (near the ADC's full scale, where it bends) or at 0; "
            "shorten the integration time or use a darker target"
        )
    if int(lit.sum()) < MIN_PIXELS:
        raise CalibrationError(
            f"the target at {distance_m:g} m is too dark to fit: {int(lit.sum())} pixel(s) reach the "
            f"{MIN_PIXEL_SNR_DB:g} dB per-frame SNR a pixel needs, {MIN_PIXELS} are needed; use a brighter "
            "or closer target or a longer integration time"
        )
    grams = []
    for g, o, ww in zip(groups, orders, w, strict=True):
        z = phasors(g)[:, lit]
        grams.append(FrequencyGroup(float(ww), frames.phase_shift_rad[g], frames.temperature_c[g], o, z @ z.conj().T))
    thermal = fit_thermal_coefficient(
        grams, reference, noise_var=float(np.median(noise[lit])), min_span_c=min_temperature_span_c
    )
    # Pass 2: the split with the thermal delay in every shift.
    pixels = height * width
    x0 = np.empty((pixels, f.size), dtype=np.complex128)
    x1 = np.empty_like(x0)
    var1 = np.empty((pixels, f.size))
    frame_var = np.empty((pixels, f.size))
    level = np.empty((pixels, f.size))
    split = []
    alpha = thermal.coefficient_m_per_c
    for i, (g, o) in enumerate(zip(groups, orders, strict=True)):
        shift = effective_shift(frames.phase_shift_rad[g], frames.temperature_c[g], float(w[i]), alpha, reference)
        x, v, gain = separate_orders(phasors(g), shift, o)
        split.append(x)
        x0[:, i], x1[:, i] = x[0], x[1]
        frame_var[:, i] = v
        var1[:, i] = np.maximum(v * gain[1], 1e-12)
        level[:, i] = frames.raw[g].astype(np.float64).mean(axis=(0, 1)).reshape(-1)
    var_dof = min(g.size - o.size for g, o in zip(groups, orders, strict=True))
    fit = fit_delay_map(x1[lit], var1[lit], w, distance_m, var_dof=max(1, var_dof))
    used_count, lit_count = int(fit.used.sum()), int(lit.sum())
    if used_count < MIN_PIXELS or used_count < MIN_SINGLE_PATH_FRACTION * lit_count:
        raise CalibrationError(
            f"the target at {distance_m:g} m is not a single flat surface: only {used_count} of the "
            f"{lit_count} lit pixels ({100 * used_count / lit_count:.0f}%) fit one path with a shared "
            f"response, {100 * MIN_SINGLE_PATH_FRACTION:.0f}% and at least {MIN_PIXELS} are needed; "
            "use a flat opaque target that fills the view, with nothing in front of it"
        )
    used = np.zeros(pixels, dtype=bool)
    used[np.flatnonzero(lit)[fit.used]] = True
    signed = signed_orders(max_harmonic, n_buckets)
    path = distance_m + fit.delay_m[fit.used]
    precision = 1.0 / np.mean(var1[used], axis=1)
    coefficients = np.stack(
        [
            harmonic_coefficients(split[i][:, used], orders[i], float(f[i]), path, precision, signed)
            for i in range(f.size)
        ]
    )
    measured = np.zeros(pixels, dtype=bool)
    measured[np.flatnonzero(lit)[fit.single_path]] = True
    offset, dark_phasor = offset_map(frames.dark, (height, width))
    kappa = leak_coefficients(x0, level - offset.reshape(-1)[:, None], dark_phasor.reshape(-1))
    delay = np.zeros(pixels)
    gain_map = np.ones(pixels)
    delay[lit] = fit.delay_m
    amplitude = fit.amplitude
    gain_map[lit] = amplitude / float(np.median(amplitude[fit.used]))
    delay[~measured] = 0.0
    gain_map[~measured] = 1.0
    kappa = np.where(measured, kappa, 0.0)
    maps = PixelMaps(
        delay_m=delay.reshape(height, width),
        gain=gain_map.reshape(height, width),
        offset_counts=offset,
        dark_phasor=dark_phasor,
        leak_coefficient=kappa.reshape(height, width),
        measured=measured.reshape(height, width),
    )
    h = fit.response
    magnitude = np.abs(h)
    info = np.maximum(fit.information, 1e-300)
    # Residual phase of one frame of one pixel: its noise over its signal.
    a_used = amplitude[fit.used]
    residual = np.sqrt(np.mean(frame_var[used] / (2.0 * (a_used[:, None] * magnitude[None, :]) ** 2), axis=0))
    delay_fit, offset_rad, departure = fit_delay(f, h, search_m=delay_range_m(f))
    ripple = float(np.sqrt(np.mean((magnitude / smooth_amplitude(f, magnitude) - 1.0) ** 2)))
    departure_rms = float(np.sqrt(np.mean(departure**2)))
    limits = EstimationSettings()
    if f.size >= MIN_FREQUENCIES_FOR_RIPPLE and (
        ripple > limits.max_amplitude_ripple or departure_rms > limits.max_phase_departure_rad
    ):
        raise CalibrationError(
            "the target is not a single flat surface: the fitted response ripples by "
            f"{100 * ripple:.0f}% in amplitude (allowed {100 * limits.max_amplitude_ripple:g}%) and its "
            f"phase departs {departure_rms:.2f} rad rms from a constant delay (allowed "
            f"{limits.max_phase_departure_rad:g} rad), as several paths at different depths make it; "
            "use a flat opaque target with nothing in front of it"
        )
    return PhaseStepEstimate(
        frequency_index=index,
        frequency_hz=f,
        response=h,
        phase_std_rad=np.sqrt(0.5 / info) / magnitude,
        amplitude_std=np.sqrt(0.5 / info) / magnitude,
        residual_phase_rad=residual,
        harmonics=Harmonics(signed, coefficients),
        maps=maps,
        thermal=thermal,
        shifts=np.array(shifts, dtype=np.int64),
        delay_m=delay_fit,
        phase_offset_rad=offset_rad,
        phase_departure_rad=departure,
        amplitude_ripple=ripple,
        used_pixels=int(used.sum()),
        lit_pixels=int(lit.sum()),
        delay_std_m=float(np.median(fit.delay_std_m[fit.used])),
    )


def calibrate_phase_steps(
    frames: PhaseStepFrames, distance_m: float, **options: float
) -> tuple[Calibration, PhaseStepEstimate]:
    """A :class:`Calibration` of the board from its phase-step sweep of the flat target.

    Parameters
    ----------
    frames : PhaseStepFrames
        With ``metadata["device"]`` naming the board (serial number, firmware).
    distance_m : float
        Distance of the target, metres.
    **options
        Passed to :func:`estimate_phase_steps`.

    Returns
    -------
    calibration : Calibration
        With the response, harmonics, pixel maps and temperature coefficient;
        ``temperature_c`` is ``T_cal``, the median frame temperature.
    estimate : PhaseStepEstimate

    Raises
    ------
    CalibrationError
        If the frames do not name their board, or as :func:`estimate_phase_steps`.
    """
    serial, firmware = sweep_identity(frames.metadata)
    est = estimate_phase_steps(frames, distance_m, **options)  # type: ignore[arg-type]
    device = frames.metadata.get("device") or {}
    steps = int(np.max(est.shifts))
    calibration = Calibration(
        frequency_index=est.frequency_index,
        frequency_hz=est.frequency_hz,
        response=est.response,
        phase_std_rad=est.phase_std_rad,
        amplitude_std=est.amplitude_std,
        residual_phase_rad=est.residual_phase_rad,
        phase_departure_rad=est.phase_departure_rad,
        delay_m=est.delay_m,
        phase_offset_rad=est.phase_offset_rad,
        amplitude_ripple=est.amplitude_ripple,
        distances_m=(float(distance_m),),
        pixels_used=(est.used_pixels,),
        distance_mismatch_m=None,
        serial_number=serial,
        firmware_version=firmware,
        source=str(frames.metadata.get("source", "")),
        temperature_c=est.thermal.reference_c,
        integration_time_us=float(frames.integration_time_us),
        created=now_iso(),
        device=dict(device) if isinstance(device, dict) else {},
        sweeps=(str(frames.metadata["path"]),) if frames.metadata.get("path") else (),
        mpitof_version=__version__,
        harmonics=est.harmonics,
        pixel_maps=est.maps,
        thermal_coefficient_m_per_c=est.thermal.coefficient_m_per_c,
        thermal_coefficient_std_m_per_c=est.thermal.coefficient_std_m_per_c,
        thermal_measured=est.thermal.measured,
        temperature_span_c=est.thermal.span_c,
        phase_steps=steps,
        n_buckets=frames.n_buckets,
    )
    return calibration, est
