"""Matching a calibration to a sweep: same board, same frequencies, then h(f).

A calibration is a property of one board at its frequency settings.  Before its
response divides a sweep's phasors, :func:`response_for_sweep` checks that the sweep
came from the board with the same serial number and that every frequency of the
sweep was calibrated, at the frequency the board read back.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mpitof.calibration.model import Calibration
from mpitof.errors import CalibrationError

#: Largest difference, Hz, between the read-back frequencies of the sweep and of the
#: calibration at one index.  1 Hz shifts the phase by 4 pi (1 Hz) (207 m) / c,
#: under 1e-5 rad, over the whole unambiguous range plus the cable offset.
MAX_FREQUENCY_MISMATCH_HZ = 1.0


def sweep_identity(metadata: dict[str, Any]) -> tuple[str, str]:
    """``(serial_number, firmware_version)`` of the board a sweep was captured on.

    Parameters
    ----------
    metadata : dict
        :attr:`mpitof.capture.reader.Sweep.metadata` (its ``device`` record).

    Raises
    ------
    CalibrationError
        If the sweep does not record its board's serial number.
    """
    device = metadata.get("device") or {}
    if not isinstance(device, dict):
        device = {}
    serial = device.get("serial_number")
    if not serial:
        where = metadata.get("path") or "the sweep"
        raise CalibrationError(
            f"{where} does not record its board's serial number, so no calibration can be "
            "matched to it"
        )
    return str(serial), str(device.get("firmware_version", ""))


def response_for_sweep(
    calibration: Calibration,
    *,
    frequency_index: np.ndarray,
    frequency_hz: np.ndarray,
    metadata: dict[str, Any],
) -> np.ndarray:
    """The calibrated response at a sweep's frequencies, after checking it applies.

    Parameters
    ----------
    calibration : Calibration
    frequency_index : (F,) int ndarray
        Frequency index n of each frame of the sweep, in the sweep's order.
    frequency_hz : (F,) float ndarray
        Frequency the board read back for each frame, Hz.
    metadata : dict
        The sweep's metadata (its ``device`` record names the board).

    Returns
    -------
    h : (F,) complex128 ndarray
        ``h(f)`` for each frame, in the sweep's order, ready for the solver's
        ``calibration=`` argument.

    Raises
    ------
    CalibrationError
        If the sweep came from a board with another serial number, if some of its
        frequency indices were not calibrated, or if a read-back frequency differs
        from the calibration's by more than :data:`MAX_FREQUENCY_MISMATCH_HZ`.  The
        message names the calibration, the board and what differs.
    """
    serial, _ = sweep_identity(metadata)
    index = np.asarray(frequency_index, dtype=np.int64)
    f = np.asarray(frequency_hz, dtype=np.float64)
    if index.shape != f.shape or index.ndim != 1:
        raise CalibrationError(
            f"frequency_index {index.shape} and frequency_hz {f.shape} must be 1-D and match"
        )
    check_plan(calibration, serial_number=serial, frequency_index=index)
    label = _label(calibration)
    known = {int(n): i for i, n in enumerate(calibration.frequency_index)}
    rows = np.array([known[int(n)] for n in index], dtype=np.int64)
    off = np.abs(f - calibration.frequency_hz[rows])
    worst = int(np.argmax(off)) if off.size else 0
    if off.size and not off[worst] <= MAX_FREQUENCY_MISMATCH_HZ:
        raise CalibrationError(
            f"{label} does not match the sweep's frequency set: at n={int(index[worst])} the "
            f"sweep ran at {f[worst]:.3f} Hz, the calibration at "
            f"{calibration.frequency_hz[rows[worst]]:.3f} Hz (allowed difference "
            f"{MAX_FREQUENCY_MISMATCH_HZ:g} Hz)"
        )
    return np.asarray(calibration.response[rows], dtype=np.complex128)


def check_plan(calibration: Calibration, *, serial_number: str, frequency_index: np.ndarray) -> None:
    """Check, before a capture, that a calibration will apply to it.

    Parameters
    ----------
    calibration : Calibration
    serial_number : str
        Serial number of the board about to capture.
    frequency_index : (F,) int ndarray
        The frequency indices planned.

    Raises
    ------
    CalibrationError
        If the board's serial number differs from the calibration's, or some
        planned index was not calibrated.
    """
    label = _label(calibration)
    if str(serial_number) != calibration.serial_number:
        raise CalibrationError(
            f"{label} was taken on board {calibration.serial_number}, but the sweep comes from "
            f"board {serial_number}; calibrate this board (mpitof calibrate) and use its calibration"
        )
    known = {int(n) for n in calibration.frequency_index}
    index = [int(n) for n in np.asarray(frequency_index).ravel()]
    missing = [n for n in index if n not in known]
    if missing:
        cal = calibration.frequency_index
        raise CalibrationError(
            f"{label} does not cover the sweep's frequency set: {len(missing)} of its "
            f"{len(index)} indices were not calibrated (e.g. n={missing[0]}); the calibration "
            f"has {cal.size} frequencies, n={_describe_indices(cal)}; calibrate over the "
            "sweep's frequencies (mpitof calibrate --frequencies ...)"
        )


def _label(calibration: Calibration) -> str:
    return str(calibration.path) if calibration.path else f"calibration {calibration.calibration_id}"


def _describe_indices(indices: np.ndarray) -> str:
    values = sorted(int(n) for n in indices)
    if values == list(range(values[0], values[-1] + 1)):
        return f"{values[0]}..{values[-1]}"
    text = ",".join(str(n) for n in values[:8])
    return text + (",..." if len(values) > 8 else "")


def calibration_attributes(calibration: Calibration, response: np.ndarray) -> dict[str, Any]:
    """What a decomposition records about the calibration it used.

    Parameters
    ----------
    calibration : Calibration
    response : (F,) complex ndarray
        The response applied, in the sweep's order (:func:`response_for_sweep`).

    Returns
    -------
    dict
        ``calibration`` (the file's absolute path, or ``"unsaved calibration <id>"``),
        ``calibration_id``,
        ``calibration_serial_number``, ``calibration_created``,
        ``calibration_temperature_c``, ``calibration_delay_m``, and the applied
        ``calibration_amplitude`` and ``calibration_phase_rad`` (F,) arrays.
    """
    h = np.asarray(response, dtype=np.complex128)
    return {
        "calibration": (
            str(calibration.path.resolve()) if calibration.path else f"unsaved calibration {calibration.calibration_id}"
        ),
        "calibration_id": calibration.calibration_id,
        "calibration_serial_number": calibration.serial_number,
        "calibration_created": calibration.created,
        "calibration_temperature_c": float(calibration.temperature_c),
        "calibration_delay_m": float(calibration.delay_m),
        "calibration_amplitude": np.abs(h),
        "calibration_phase_rad": np.angle(h),
    }
