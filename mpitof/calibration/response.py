"""What the response fit is told and what it returns.

Owns :class:`EstimationSettings` (the limits that decide which pixels enter the fit
and whether a target is usable), :class:`CaptureFit` (what the fit made of one
capture) and :class:`ResponseEstimate` (the response h(f) and how well it is known).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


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
