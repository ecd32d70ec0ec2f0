"""Checks of the arguments of :func:`~mpitof.solver.decompose`, done once at the
public entry: each returns the value in the form the solver uses, or raises
:class:`~mpitof.errors.SolverError` naming the argument.
"""

from __future__ import annotations

import numbers

import numpy as np

from mpitof.errors import SolverError
from mpitof.solver.harmonics import Harmonics


def check_z(z: object) -> np.ndarray:
    if not isinstance(z, np.ndarray):
        raise SolverError(f"z must be a complex numpy array, got {type(z).__name__}")
    if z.dtype not in (np.complex64, np.complex128):
        raise SolverError(
            f"z must be complex64 or complex128 (phasors), got {z.dtype}; "
            "turn raw counts into phasors with mpitof.solver.phasors(raw)"
        )
    if z.ndim < 1 or z.shape[-1] == 0:
        raise SolverError(f"z must have shape (..., F) with F >= 1, got {z.shape}")
    return z


def check_int(name: str, value: object, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise SolverError(f"{name} must be an integer in [{low}, {high}], got {value!r}")
    if not low <= int(value) <= high:
        raise SolverError(f"{name} must be in [{low}, {high}], got {value}")
    return int(value)


def check_open_unit(name: str, value: object) -> float:
    try:
        out = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise SolverError(f"{name} must be a number in (0, 1), got {value!r}") from None
    if not 0.0 < out < 1.0:
        raise SolverError(f"{name} must be in (0, 1), got {value!r}")
    return out


def check_sigma(noise_sigma: object, pix_shape: tuple[int, ...]) -> np.ndarray | None:
    if noise_sigma is None:
        return None
    try:
        s = np.asarray(noise_sigma, dtype=np.float64)
    except (TypeError, ValueError):
        raise SolverError("noise_sigma must be a number or an array of numbers") from None
    try:
        s = np.broadcast_to(s, pix_shape)
    except ValueError:
        raise SolverError(
            f"noise_sigma of shape {s.shape} does not match the pixel shape {pix_shape}"
        ) from None
    if not np.all(np.isfinite(s)) or np.any(s < 0.0):
        raise SolverError("noise_sigma must be finite and >= 0")
    return s.reshape(-1)


def check_calibration(calibration: object, n_freq: int) -> np.ndarray | None:
    if calibration is None:
        return None
    try:
        h = np.asarray(calibration, dtype=np.complex128)
    except (TypeError, ValueError):
        raise SolverError("calibration must be an array of complex numbers") from None
    if h.shape != (n_freq,):
        raise SolverError(f"calibration must have shape ({n_freq},), got {h.shape}")
    if not np.all(np.isfinite(h)) or np.any(h == 0):
        raise SolverError("calibration must be finite and nonzero at every frequency")
    return h


def check_mask(mask: object, shape: tuple[int, ...]) -> np.ndarray | None:
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.dtype != np.bool_:
        raise SolverError(f"mask must be a bool array (True = exclude), got {m.dtype}")
    try:
        m = np.broadcast_to(m, shape)
    except ValueError:
        raise SolverError(f"mask of shape {m.shape} does not broadcast to z's {shape}") from None
    return m.reshape(-1, shape[-1])


def check_harmonics(harmonics: object, n_freq: int) -> Harmonics | None:
    """The significant orders of ``harmonics`` (None if there are none)."""
    if harmonics is None:
        return None
    if not isinstance(harmonics, Harmonics):
        raise SolverError(f"harmonics must be a Harmonics, got {type(harmonics).__name__}")
    if harmonics.frequency_count != n_freq:
        raise SolverError(
            f"harmonics has coefficients for {harmonics.frequency_count} frequencies, "
            f"the sweep has {n_freq}"
        )
    kept = harmonics.significant()
    return kept if kept.orders.size else None
