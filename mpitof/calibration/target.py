"""A calibration from captured sweeps of a flat target at known distances."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mpitof import __version__
from mpitof.calibration.apply import MAX_FREQUENCY_MISMATCH_HZ, sweep_identity
from mpitof.calibration.estimate import estimate_response
from mpitof.calibration.model import Calibration
from mpitof.calibration.response import EstimationSettings, ResponseEstimate
from mpitof.capture.fileformat import now_iso
from mpitof.capture.reader import Sweep
from mpitof.errors import CalibrationError


def calibrate_sweeps(
    sweeps: Sequence[Sweep],
    distances_m: Sequence[float],
    *,
    settings: EstimationSettings | None = None,
) -> tuple[Calibration, ResponseEstimate]:
    """Estimate a board's response from one or more sweeps of a flat target.

    Parameters
    ----------
    sweeps : sequence of Sweep
        Complete sweeps of a flat opaque target that fills the view, one per
        distance, all from the same board over the same frequency indices.
    distances_m : sequence of float
        The target's distance in each sweep, metres, in (0, 1000].
    settings : EstimationSettings, optional
        Limits of the fit (see :func:`~mpitof.calibration.estimate.estimate_response`).

    Returns
    -------
    calibration : Calibration
        With the board's serial number, firmware, the median board temperature,
        the date, and the fit's figures; ``path`` is None until saved.
    estimate : ResponseEstimate
        The fit itself, with what it made of each sweep (pixels used, SNR, masks).

    Raises
    ------
    CalibrationError
        If a sweep is incomplete, the sweeps come from different boards or
        frequencies, or the target is too dark or not flat (the message says why).
    """
    sweeps = list(sweeps)
    distances = [float(d) for d in distances_m]
    if not sweeps:
        raise CalibrationError("no calibration sweep given")
    if len(sweeps) != len(distances):
        raise CalibrationError(f"{len(sweeps)} sweep(s) but {len(distances)} distance(s); give one per sweep")
    first = sweeps[0]
    serial, firmware = sweep_identity(first.metadata)
    order = np.argsort(first.frequency_index, kind="stable")
    for i, sweep in enumerate(sweeps):
        name = sweep.path or f"calibration sweep {i + 1}"
        missing = sweep.metadata.get("missing_indices") or []
        if missing or len(sweep) == 0:
            raise CalibrationError(
                f"{name} is incomplete ({len(missing)} frequencies missing); finish it with "
                "mpitof capture --resume first"
            )
        other, _ = sweep_identity(sweep.metadata)
        if other != serial:
            raise CalibrationError(
                f"{name} comes from board {other}, the first calibration sweep from board {serial}; "
                "calibrate one board at a time"
            )
        if not np.array_equal(np.sort(sweep.frequency_index), first.frequency_index[order]):
            raise CalibrationError(f"{name} covers other frequency indices than the first calibration sweep")
    raws = []
    for sweep in sweeps:
        own = np.argsort(sweep.frequency_index, kind="stable")
        off = np.abs(sweep.frequency_hz[own] - first.frequency_hz[order])
        if off.max() > MAX_FREQUENCY_MISMATCH_HZ:
            raise CalibrationError(
                f"{sweep.path or 'a calibration sweep'} read back frequencies up to {off.max():.3f} Hz "
                "away from the first sweep's at the same indices"
            )
        raws.append(sweep.raw[own])
    estimate = estimate_response(raws, first.frequency_hz[order], distances, settings=settings)
    temperatures = np.concatenate([np.asarray(s.temperature_c, dtype=float) for s in sweeps])
    temperatures = temperatures[np.isfinite(temperatures)]
    device = first.metadata.get("device") or {}
    calibration = Calibration(
        frequency_index=np.asarray(first.frequency_index[order], dtype=np.int64),
        frequency_hz=np.asarray(first.frequency_hz[order], dtype=np.float64),
        response=estimate.response,
        phase_std_rad=estimate.phase_std_rad,
        amplitude_std=estimate.amplitude_std,
        residual_phase_rad=estimate.residual_phase_rad,
        phase_departure_rad=estimate.phase_departure_rad,
        delay_m=estimate.delay_m,
        phase_offset_rad=estimate.phase_offset_rad,
        amplitude_ripple=estimate.amplitude_ripple,
        distances_m=tuple(distances),
        pixels_used=tuple(c.used_pixels for c in estimate.captures),
        distance_mismatch_m=estimate.distance_mismatch_m,
        serial_number=serial,
        firmware_version=firmware,
        source=str(first.metadata.get("source", "")),
        temperature_c=float(np.median(temperatures)) if temperatures.size else float("nan"),
        integration_time_us=float(np.median(first.integration_time_us)),
        created=now_iso(),
        device=dict(device) if isinstance(device, dict) else {},
        sweeps=tuple(str(s.path) for s in sweeps if s.path is not None),
        mpitof_version=__version__,
    )
    return calibration, estimate
