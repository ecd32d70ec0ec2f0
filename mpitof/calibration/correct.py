"""Applying a full calibration to a sweep: what the solver is given, and what it gives back.

:func:`prepare` checks that the calibration belongs to the sweep (board, frequencies,
frame size, bucket count), removes each pixel's leak, divides by its gain, and
returns a :class:`CalibratedSweep`: the phasors, ``h(f)`` and the
:class:`~mpitof.solver.harmonics.Harmonics` for the solver, and the per-pixel depth
offset (delay map plus thermal drift) to subtract from the depths it finds.

Notes
-----
After :func:`prepare` a pixel's phasor divided by ``h(f)`` is

.. math::

    z_{cal}(f) = \\frac{z(f) - L_p(f)}{h(f)\\, g_p}
      = \\sum_k a_k \\Bigl[e^{j w d_k'} + \\sum_i b_i(f)\\, e^{j s_i w d_k'}\\Bigr],
    \\qquad d_k' = d_k + \\delta_p + \\alpha (T - T_{cal}),

with real ``a_k >= 0`` and ``w = 4 pi f / c``.  The delay moves harmonic ``i`` by
``s_i`` times the fundamental's phase, so no rotation of the phasor can remove it:
the solver finds ``d_k'`` and the caller subtracts :attr:`CalibratedSweep.depth_offset_m`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from mpitof.calibration.apply import calibration_attributes, response_for_sweep
from mpitof.calibration.harmonics import bucket_phasors
from mpitof.calibration.model import Calibration
from mpitof.errors import CalibrationError
from mpitof.solver.harmonics import Harmonics, signed_orders

#: What to run when a calibration lacks the phase-step data.
_FIX = "run mpitof calibrate on a board whose firmware can shift its phase (protocol 1.1)"


@dataclasses.dataclass(frozen=True)
class CalibratedSweep:
    """A sweep ready for the solver.

    Attributes
    ----------
    z : (H, W, F) complex128 ndarray
        Phasors with the leak removed and divided by the gain map, not yet by
        ``h``: pass them with ``response`` as the solver's ``calibration=``.
    response : (F,) complex128 ndarray
        ``h(f)`` in the sweep's frame order.
    harmonics : Harmonics or None
        ``b_i(f)`` in the sweep's frame order (None when not applied).
    frequency_hz : (F,) float64 ndarray
    depth_offset_m : (H, W) float64 ndarray
        ``delta_p + alpha (T - T_cal)``: subtract it from every depth the solver
        returns for the pixel (:meth:`true_depth`).
    thermal_offset_m : float
        ``alpha (T - T_cal)`` (0 when alpha was not measured or T is unknown).
    temperature_c : float
        Median temperature of the sweep's frames (NaN when unknown).
    attributes : dict
        What a decomposition records about the calibration
        (:func:`~mpitof.calibration.apply.calibration_attributes` plus
        ``calibration_harmonics``, ``calibration_pixel_maps`` and
        ``calibration_thermal_offset_m``).
    gain : (H, W) float64 ndarray or None
        The gain map applied to ``z``, cropped to the sweep's window (None when
        the pixel maps were not applied): the raw phasor noise in ``z`` is
        divided by it.
    """

    z: np.ndarray
    response: np.ndarray
    harmonics: Harmonics | None
    frequency_hz: np.ndarray
    depth_offset_m: np.ndarray
    thermal_offset_m: float
    temperature_c: float
    attributes: dict[str, Any]
    gain: np.ndarray | None = None

    @property
    def z_calibrated(self) -> np.ndarray:
        """(H, W, F) ``z / h``: the phasors of the module Notes."""
        return self.z / self.response

    def true_depth(self, depth_m: np.ndarray) -> np.ndarray:
        """Depths (H, W, K) from the solver, less each pixel's :attr:`depth_offset_m`."""
        return np.asarray(depth_m, dtype=np.float64) - self.depth_offset_m[..., None]


def prepare(
    sweep: Any,
    calibration: Calibration,
    *,
    harmonics: bool | None = None,
    pixel_maps: bool | None = None,
) -> CalibratedSweep:
    """Apply a calibration to a sweep, for the solver.

    Parameters
    ----------
    sweep : Sweep or mapping
        A :class:`~mpitof.capture.reader.Sweep`, or anything with its attributes
        (or keys): ``raw`` (F, N, H, W) counts, ``frequency_index`` (F,),
        ``frequency_hz`` (F,), ``temperature_c`` (F,) and ``metadata`` (its
        ``device`` record names the board); optionally ``roi``, the readout
        window ``(x0, x1, y0, y1)`` its frames cover, to which the
        calibration's full-sensor pixel maps are cropped.
    calibration : Calibration
    harmonics : bool, optional
        True: harmonic correction is required (refused without harmonic data);
        False: none; None (default): when the calibration has it.
    pixel_maps : bool, optional
        The same for the delay, gain and leak maps.

    Returns
    -------
    CalibratedSweep

    Raises
    ------
    CalibrationError
        If the calibration is from another board or does not cover the sweep's
        frequencies (:func:`~mpitof.calibration.apply.response_for_sweep`), if
        harmonic correction or maps are required and the calibration has none, if
        its maps do not have the frames' shape (or, for a windowed sweep, do not
        contain its window), or if it was made with another number of buckets.
        One line, naming the fix.
    """
    raw, index, hz, temperature, metadata = _unpack(sweep)
    roi = sweep.get("roi") if isinstance(sweep, dict) else getattr(sweep, "roi", None)
    response = response_for_sweep(calibration, frequency_index=index, frequency_hz=hz, metadata=metadata)
    label = str(calibration.path) if calibration.path else f"calibration {calibration.calibration_id}"
    height, width = raw.shape[2], raw.shape[3]
    n_buckets = raw.shape[1]
    known = {int(n): i for i, n in enumerate(calibration.frequency_index)}
    rows = np.array([known[int(n)] for n in index], dtype=np.int64)

    use_harmonics = calibration.harmonics is not None if harmonics is None else bool(harmonics)
    chosen: Harmonics | None = None
    if use_harmonics:
        if calibration.harmonics is None:
            raise CalibrationError(f"{label} has no harmonic coefficients (made without phase steps); {_FIX}")
        chosen = _fold(calibration.harmonics, rows, n_buckets, label)
    use_maps = calibration.pixel_maps is not None if pixel_maps is None else bool(pixel_maps)
    z = bucket_phasors(raw)  # (F, H, W)
    gain: np.ndarray | None = None
    depth_offset = np.zeros((height, width))
    if use_maps:
        maps = calibration.pixel_maps
        if maps is None:
            raise CalibrationError(f"{label} has no pixel maps (made without phase steps); {_FIX}")
        if roi is not None and maps.shape != (height, width):
            maps = _crop(maps, roi, label)
        if maps.shape != (height, width):
            raise CalibrationError(
                f"{label} has pixel maps of {maps.shape[1]}x{maps.shape[0]} pixels but the sweep's frames "
                f"are {width}x{height}; calibrate at the frame size you capture"
            )
        if n_buckets != calibration.n_buckets:
            raise CalibrationError(
                f"{label} measured its leak map with {calibration.n_buckets} buckets but the sweep has "
                f"{n_buckets}; calibrate with the bucket count you capture"
            )
        level = raw.astype(np.float64).mean(axis=1)
        z = (z - maps.leak(level)) / maps.gain
        depth_offset = depth_offset + maps.delay_m
        gain = np.asarray(maps.gain, dtype=np.float64)
    finite = temperature[np.isfinite(temperature)]
    sweep_t = float(np.median(finite)) if finite.size else math.nan
    thermal = 0.0
    if calibration.thermal_measured and math.isfinite(sweep_t) and math.isfinite(calibration.temperature_c):
        thermal = calibration.thermal_coefficient_m_per_c * (sweep_t - calibration.temperature_c)
    depth_offset = depth_offset + thermal
    attributes = calibration_attributes(calibration, response)
    attributes.update(
        calibration_harmonics=chosen is not None,
        calibration_pixel_maps=bool(use_maps),
        calibration_thermal_offset_m=float(thermal),
    )
    return CalibratedSweep(
        z=np.moveaxis(z, 0, -1).copy(),
        response=response,
        harmonics=chosen,
        frequency_hz=hz,
        depth_offset_m=depth_offset,
        thermal_offset_m=float(thermal),
        temperature_c=sweep_t,
        attributes=attributes,
        gain=gain,
    )


def _crop(maps: Any, roi: Any, label: str) -> Any:
    """The full-sensor pixel maps cut to a sweep's readout window ``(x0, x1, y0, y1)``."""
    x0, x1, y0, y1 = (int(v) for v in roi)
    try:
        return maps.crop((x0, x1, y0, y1))
    except ValueError:
        raise CalibrationError(
            f"{label} has pixel maps of {maps.shape[1]}x{maps.shape[0]} pixels, which do not contain the "
            f"sweep's window x {x0}:{x1}, y {y0}:{y1}; calibrate at the full sensor size"
        ) from None


def _fold(measured: Harmonics, rows: np.ndarray, n_buckets: int, label: str) -> Harmonics:
    """The orders that N-bucket sampling folds, at the sweep's frequencies."""
    top = int(np.max(np.abs(measured.orders))) if measured.orders.size else 1
    wanted = signed_orders(max(top, 1), n_buckets)
    position = {int(s): i for i, s in enumerate(measured.orders)}
    missing = [int(s) for s in wanted if int(s) not in position]
    if missing:
        raise CalibrationError(
            f"{label} did not measure the harmonic order(s) {missing} that {n_buckets}-bucket sampling "
            "folds; calibrate with the bucket count you capture"
        )
    columns = [position[int(s)] for s in wanted]
    return Harmonics(wanted, measured.coefficients[np.ix_(rows, columns)])


def _unpack(sweep: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    def get(name: str) -> Any:
        if isinstance(sweep, dict):
            if name not in sweep:
                raise CalibrationError(f"the sweep given to prepare lacks {name!r}")
            return sweep[name]
        return getattr(sweep, name)

    raw = np.asarray(get("raw"))
    if raw.ndim != 4 or raw.shape[1] < 3 or not np.issubdtype(raw.dtype, np.integer):
        raise CalibrationError(f"raw must be (F, N, H, W) integer counts, got {raw.dtype}{raw.shape}")
    index = np.asarray(get("frequency_index"), dtype=np.int64)
    hz = np.asarray(get("frequency_hz"), dtype=np.float64)
    temperature = np.asarray(get("temperature_c"), dtype=np.float64)
    if index.shape != (raw.shape[0],) or hz.shape != index.shape or temperature.shape != index.shape:
        raise CalibrationError(
            f"frequency_index {index.shape}, frequency_hz {hz.shape} and temperature_c {temperature.shape} "
            f"must each have one value per frame ({raw.shape[0]})"
        )
    metadata = get("metadata") or {}
    return raw, index, hz, temperature, dict(metadata)
