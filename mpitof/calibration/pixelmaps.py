"""The per-pixel maps of a board: delay, gain, offset and the leak of its taps.

:class:`PixelMaps` holds them; :func:`fit_delay_map` fits the response ``h(f)``
and the delay map to the ghost-free fundamental of a flat target;
:func:`offset_map` and :func:`leak_coefficients` come from the dark exposures and
the order that does not rotate under a phase shift.

Notes
-----
A flat target at ``d`` shows pixel ``p`` one path, and its own delay
``delta_p`` lengthens it, so the fundamental at zero shift is

.. math::

    X_1(p, f) = A_p\\, h(f)\\, e^{j w (d + \\delta_p)}, \\qquad w = 4 \\pi f / c,

with a real ``A_p > 0`` (gain times reflectance: a reflectance has no phase).  The
split between ``h`` and ``delta`` is fixed by making the map's weighted mean 0, so
the bulk of the delay stays in ``h``.  The pixel's two taps differ in gain: the
taps' mismatch adds to the phasor a leak proportional to the pixel's level above
its offset, ``L_p(f) = z_dark,p + kappa_p (DC_p(f) - o_p)`` (``kappa`` is about
``eps (-1 + j)`` for a gain ``1 + eps`` of the second tap, 4 buckets).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import special

from mpitof.calibration.curve import dc_amplitude
from mpitof.calibration.harmonics import bucket_phasors

#: Passes of the alternating fit of h, the amplitudes and the delays.
_ITERATIONS = 8
#: Probability that the single-path test rejects a pixel that is only noisy.
OUTLIER_FALSE_ALARM = 1e-3
#: Largest delay, metres, of a pixel of the flat target: a board's delay map is a few
#: cm, so a pixel further off sees something else (in front of the target, or behind).
MAX_PIXEL_DELAY_M = 0.2


@dataclasses.dataclass(frozen=True)
class PixelMaps:
    """Fixed-pattern maps of the sensor, all (H, W).

    Attributes
    ----------
    delay_m : float64
        ``delta_p``, the pixel's extra path in metres, weighted mean 0 (the caller
        subtracts it, plus the thermal term, from the solver's depths).
    gain : float64
        Relative gain, median 1 over the measured pixels (includes the target's
        reflectance pattern, uniform for a good target).
    offset_counts : float64
        Level of the pixel with no light, counts (0 where not measured).
    dark_phasor : complex128
        Phasor of the dark exposures (what the offset leaves after the taps'
        mismatch).
    leak_coefficient : complex128
        ``kappa_p``: leak per count of level above the offset.
    measured : bool
        Pixels whose maps were measured (lit, unclipped, and a single path of the
        target); the others hold delay 0, gain 1, no leak.
    """

    delay_m: np.ndarray
    gain: np.ndarray
    offset_counts: np.ndarray
    dark_phasor: np.ndarray
    leak_coefficient: np.ndarray
    measured: np.ndarray

    FIELDS = ("delay_m", "gain", "offset_counts", "dark_phasor", "leak_coefficient", "measured")
    _DTYPES = (np.float64, np.float64, np.float64, np.complex128, np.complex128, np.bool_)

    def __post_init__(self) -> None:
        shape = np.shape(self.delay_m)
        for name, dtype in zip(self.FIELDS, self._DTYPES, strict=True):
            value = np.asarray(getattr(self, name), dtype=dtype)
            if value.ndim != 2 or value.shape != shape:
                raise ValueError(f"pixel map {name} must have shape {shape}, got {value.shape}")
            object.__setattr__(self, name, value)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return int(self.delay_m.shape[0]), int(self.delay_m.shape[1])

    def crop(self, roi: tuple[int, int, int, int]) -> PixelMaps:
        """The maps of the pixels ``x0 <= x < x1``, ``y0 <= y < y1`` of ``roi = (x0, x1, y0, y1)``.

        Raises
        ------
        ValueError
            If the window is not inside the maps.
        """
        x0, x1, y0, y1 = (int(v) for v in roi)
        height, width = self.shape
        if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
            raise ValueError(f"window x {x0}:{x1}, y {y0}:{y1} is not inside maps of {width}x{height} pixels")
        return PixelMaps(*(np.asarray(getattr(self, name))[y0:y1, x0:x1] for name in self.FIELDS))

    def leak(self, dc_counts: np.ndarray) -> np.ndarray:
        """(..., H, W) complex leak for pixel levels ``dc_counts`` (..., H, W)."""
        return self.dark_phasor + self.leak_coefficient * (dc_counts - self.offset_counts)


@dataclasses.dataclass(frozen=True)
class DelayFit:
    """What :func:`fit_delay_map` found.

    Attributes
    ----------
    response : (F,) complex128 ndarray
        ``h(f)``, ``|h|`` extrapolating to 1 at f = 0.
    amplitude : (P,) float64 ndarray
        ``A_p`` (same scale).
    delay_m : (P,) float64 ndarray
        ``delta_p``, weighted mean 0.
    delay_std_m : (P,) float64 ndarray
        One-sigma statistical uncertainty of ``delta_p``.
    used : (P,) bool ndarray
        Pixels that entered ``h``.
    single_path : (P,) bool ndarray
        Pixels whose own fit is a single path by a test that almost never fails a
        good pixel (false alarm 1e-9): their maps hold.
    information : (F,) float64 ndarray
        ``sum_p A_p^2 / var X_1``: the precision of ``h(f)``.
    """

    response: np.ndarray
    amplitude: np.ndarray
    delay_m: np.ndarray
    delay_std_m: np.ndarray
    used: np.ndarray
    information: np.ndarray
    single_path: np.ndarray


def fit_delay_map(
    x1: np.ndarray, var: np.ndarray, w: np.ndarray, distance_m: float, *, var_dof: int
) -> DelayFit:
    """Fit ``X_1(p, f) = A_p h(f) exp(j w (d + delta_p))`` (module Notes).

    Parameters
    ----------
    x1 : (P, F) complex ndarray
        Fundamental of each pixel and frequency at zero shift.
    var : (P, F) float ndarray
        Its variance (> 0), estimated with ``var_dof`` complex degrees of freedom.
    w : (F,) float ndarray
        ``4 pi f / c``.
    distance_m : float
        ``d``.
    var_dof : int
        Complex degrees of freedom of each ``var`` (frames less orders).

    Returns
    -------
    DelayFit
        ``used`` marks the pixels that pass the single-path test: ``t_p = sum_f
        |X_1 - A_p h e^{j w (d + delta_p)}|^2 / var / (F - 1)`` under the ``1 -
        OUTLIER_FALSE_ALARM`` quantile of ``F(2 (F - 1), 2 var_dof)``, and
        ``|delta_p|`` at most :data:`MAX_PIXEL_DELAY_M`.  While fewer than a quarter
        pass, ``h`` is refitted on the quarter that fits best.
    """
    y = x1 * np.exp(-1j * w * distance_m)[None, :]
    weight = 1.0 / var
    count = y.shape[0]
    dof = max(1, w.size - 1)
    threshold = float(special.fdtri(2 * dof, 2 * max(1, var_dof), 1.0 - OUTLIER_FALSE_ALARM))
    core = max(1, count // 4)
    used = np.ones(count, dtype=bool)
    h = np.sum(weight * y, axis=0) / np.sum(weight, axis=0)  # every pixel nearly in phase
    delay = np.zeros(y.shape[0])
    amplitude = np.ones(y.shape[0])
    for _ in range(_ITERATIONS):
        u = y / h[None, :]
        uw = weight * np.abs(h[None, :]) ** 2  # precision of u
        for _ in range(2):  # Gauss-Newton on the phase slope, amplitude real
            r = u * np.exp(-1j * w[None, :] * delay[:, None])
            amplitude = np.sum(uw * r.real, axis=1) / np.sum(uw, axis=1)
            psi = np.angle(r * np.sign(amplitude)[:, None])
            delay += np.sum(uw * np.abs(r) ** 2 * w * psi, axis=1) / np.sum(uw * np.abs(r) ** 2 * w**2, axis=1)
        r = u * np.exp(-1j * w[None, :] * delay[:, None])
        amplitude = np.sum(uw * r.real, axis=1) / np.sum(uw, axis=1)
        model = amplitude[:, None] * np.exp(1j * w[None, :] * delay[:, None])
        t = np.sum(weight * np.abs(y - model * h[None, :]) ** 2, axis=1) / dof
        t = np.where(np.abs(delay) <= MAX_PIXEL_DELAY_M, t, np.inf)
        used = t <= threshold
        if used.sum() < core:  # a poor start or a mixed view: the best quarter leads
            used = np.zeros(count, dtype=bool)
            used[np.argpartition(t, core - 1)[:core]] = True
        wm = weight[used] * np.conj(model[used])
        h = np.sum(wm * y[used], axis=0) / np.sum(weight[used] * np.abs(model[used]) ** 2, axis=0)
        # Gauge: the delay map's weighted mean is 0, the amplitudes' mean positive.
        q = amplitude**2 * np.sum(weight * np.abs(h[None, :]) ** 2 * w**2, axis=1)
        mean = float(np.sum(q[used] * delay[used]) / np.sum(q[used]))
        delay -= mean
        h = h * np.exp(1j * w * mean)
        if np.sum(amplitude[used]) < 0:
            amplitude, h = -amplitude, -h
    model = amplitude[:, None] * np.exp(1j * w[None, :] * delay[:, None])
    t = np.sum(weight * np.abs(y - model * h[None, :]) ** 2, axis=1) / dof
    near = np.abs(delay) <= MAX_PIXEL_DELAY_M
    passed = (t <= threshold) & near
    single_path = (t <= float(special.fdtri(2 * dof, 2 * max(1, var_dof), 1.0 - 1e-9))) & near
    if passed.any():
        used = passed
    scale = dc_amplitude(w, np.abs(h))
    h = h / scale
    amplitude = amplitude * scale
    precision = amplitude**2 * np.sum(weight * np.abs(h[None, :]) ** 2 * w**2, axis=1)
    with np.errstate(divide="ignore"):
        delay_std = np.where(precision > 0, 1.0 / np.sqrt(2.0 * precision), math.inf)
    information = np.sum(weight[used] * amplitude[used, None] ** 2, axis=0)
    return DelayFit(h, amplitude, delay, delay_std, used, information, single_path)


def offset_map(dark: np.ndarray | None, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) offset in counts and (H, W) dark phasor of the dark exposures (zeros without)."""
    if dark is None or dark.shape[0] == 0:
        return np.zeros(shape), np.zeros(shape, dtype=np.complex128)
    offset = dark.astype(np.float64).mean(axis=(0, 1))
    return offset, bucket_phasors(dark).mean(axis=0)


def leak_coefficients(x0: np.ndarray, level: np.ndarray, dark_phasor: np.ndarray) -> np.ndarray:
    """``kappa_p`` from the non-rotating order ``x0`` (P, F) and the level above the offset (P, F)."""
    excess = x0 - dark_phasor[:, None]
    norm = np.sum(level**2, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        kappa = np.where(norm > 0, np.sum(level * excess, axis=1) / norm, 0.0)
    return kappa
