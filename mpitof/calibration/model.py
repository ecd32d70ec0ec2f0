"""The calibration of one board: its response h(f), harmonics and maps, and where it came from."""

from __future__ import annotations

import dataclasses
import hashlib
import math
from pathlib import Path
from typing import Any

import numpy as np

from mpitof.calibration.pixelmaps import PixelMaps
from mpitof.solver.harmonics import Harmonics


@dataclasses.dataclass(frozen=True)
class Calibration:
    """A board's per-frequency complex response, as measured on a flat target.

    Attributes
    ----------
    frequency_index : (F,) int ndarray
        Frequency indices n of the calibration sweep (f = n * f0), ascending.
    frequency_hz : (F,) float64 ndarray
        Frequencies the board read back for them, Hz.
    response : (F,) complex128 ndarray
        ``h(f)``; a calibrated phasor is ``z / h``.  Its amplitude is the contrast
        relative to zero frequency.
    phase_std_rad, amplitude_std, residual_phase_rad, phase_departure_rad : (F,) float64 ndarray
        Statistical phase uncertainty of ``h``, relative amplitude uncertainty, rms
        phase error of one pixel after calibration, and the per-frequency phase
        terms left once the constant delay is removed (see
        :class:`~mpitof.calibration.response.ResponseEstimate`).
    delay_m : float
        Constant delay of the system as a path length, metres.
    phase_offset_rad : float
        Frequency-independent phase of the constant-delay line.
    amplitude_ripple : float
        Rms relative departure of ``|h|`` from a smooth curve.
    distances_m : tuple of float
        Distance of the flat target in each calibration sweep.
    pixels_used : tuple of int
        Pixels that entered the fit, per sweep.
    distance_mismatch_m : float or None
        Delay between the sweeps' own responses (None with one sweep).
    serial_number : str
        Serial number of the board calibrated.
    firmware_version : str
        Its firmware version.
    source : str
        ``"emulator"`` or ``"hardware"``.
    temperature_c : float
        Median board temperature over the calibration sweeps, degrees Celsius.
    integration_time_us : float
        Integration time of the calibration sweeps, microseconds.
    created : str
        When the calibration was made, ISO 8601 with the UTC offset.
    device : dict
        The device record of the first calibration sweep (URL, identity...).
    sweeps : tuple of str
        Files of the calibration sweeps, when they came from files.
    mpitof_version : str
        Version of mpitof that made the calibration.
    harmonics : Harmonics or None
        The folded harmonic orders and ``b_i(f)`` at the calibration's frequencies
        (rows in ``frequency_index`` order), from a phase-step sweep; None for a
        flat-target calibration without phase steps.
    pixel_maps : PixelMaps or None
        Delay, gain, offset and leak maps (phase-step calibrations only).
    thermal_coefficient_m_per_c : float
        ``alpha``, metres of path per degree from ``temperature_c`` (0 when not
        measured).
    thermal_coefficient_std_m_per_c : float
        Its one-sigma uncertainty (NaN when not measured).
    thermal_measured : bool
        Whether the calibration's frames spanned enough temperature to measure alpha.
    temperature_span_c : float
        Widest temperature span of one frequency's frames (NaN when unknown).
    phase_steps : int
        Phase shifts per frequency of the sweep that made it (0: no phase steps).
    n_buckets : int
        Buckets per frame of the calibration sweeps (the leak map depends on it).
    path : Path or None
        The calibration file, once saved or loaded.
    """

    frequency_index: np.ndarray
    frequency_hz: np.ndarray
    response: np.ndarray
    phase_std_rad: np.ndarray
    amplitude_std: np.ndarray
    residual_phase_rad: np.ndarray
    phase_departure_rad: np.ndarray
    delay_m: float
    phase_offset_rad: float
    amplitude_ripple: float
    distances_m: tuple[float, ...]
    pixels_used: tuple[int, ...]
    distance_mismatch_m: float | None
    serial_number: str
    firmware_version: str
    source: str
    temperature_c: float
    integration_time_us: float
    created: str
    device: dict[str, Any]
    sweeps: tuple[str, ...]
    mpitof_version: str
    harmonics: Harmonics | None = None
    pixel_maps: PixelMaps | None = None
    thermal_coefficient_m_per_c: float = 0.0
    thermal_coefficient_std_m_per_c: float = math.nan
    thermal_measured: bool = False
    temperature_span_c: float = math.nan
    phase_steps: int = 0
    n_buckets: int = 4
    path: Path | None = None

    def __post_init__(self) -> None:
        count = int(np.asarray(self.frequency_index).size)
        if self.harmonics is not None and self.harmonics.frequency_count != count:
            raise ValueError(
                f"the harmonic coefficients cover {self.harmonics.frequency_count} frequencies, "
                f"the calibration {count}"
            )

    @property
    def calibration_id(self) -> str:
        """A 16-hex-digit fingerprint of the response, harmonics, maps, board and date.

        The decomposition records it, so a result can be traced to the exact
        calibration that made it even if the file is renamed.  A calibration
        without harmonics or maps keeps the fingerprint it had before they existed.
        """
        digest = hashlib.sha256()
        digest.update(np.ascontiguousarray(self.frequency_index, dtype="<i8").tobytes())
        digest.update(np.ascontiguousarray(self.response, dtype="<c16").tobytes())
        digest.update(self.serial_number.encode())
        digest.update(self.created.encode())
        if self.harmonics is not None:
            digest.update(b"harmonics")
            digest.update(np.ascontiguousarray(self.harmonics.orders, dtype="<i8").tobytes())
            digest.update(np.ascontiguousarray(self.harmonics.coefficients, dtype="<c16").tobytes())
        if self.pixel_maps is not None:
            digest.update(b"pixel_maps")
            for name in PixelMaps.FIELDS:
                value = np.asarray(getattr(self.pixel_maps, name))
                digest.update(str(value.shape).encode())
                digest.update(np.ascontiguousarray(value).tobytes())
        if self.thermal_measured:
            digest.update(f"thermal {self.thermal_coefficient_m_per_c!r}".encode())
        return digest.hexdigest()[:16]

    @property
    def has_harmonics(self) -> bool:
        """True when the calibration measured the correlation's harmonics."""
        return self.harmonics is not None

    def describe(self) -> str:
        """One line: the board, the frequencies, the date and the fitted delay."""
        n = self.frequency_index
        return (
            f"calibration {self.calibration_id} of board {self.serial_number} "
            f"(firmware {self.firmware_version}, {self.source}), {n.size} frequencies "
            f"n={int(n.min())}..{int(n.max())}, made {self.created} at {self.temperature_c:.1f} C, "
            f"target at {', '.join(f'{d:g}' for d in self.distances_m)} m; "
            f"constant delay {self.delay_m:.3f} m"
            + (f"; {self.phase_steps} phase steps" if self.phase_steps else "")
        )
