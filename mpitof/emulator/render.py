"""What the sensor computes: mean photo-electrons, noisy counts and analytic phasors.

:class:`SceneReturns` holds what the renderer needs of a scene, flattened over the
pixels (each layer's depth, velocity and return amplitude, the DC level of each
pixel), and places the moving layers at a board time.  :func:`mean_electrons`
builds the harmonic terms of the correlation (fundamental and, for a square
correlation, its odd harmonics, each with the scene's interreflection spread and the
pixel's fixed-pattern delay), samples them at the N buckets and applies the
pixel's gain and tap mismatch.  :func:`digitize` turns the means into the counts of
one exposure (noise, offsets, the ADC), and :func:`scene_phasors` and
:func:`phasor_noise_variance` are the analytic phasors and their noise.
:class:`~mpitof.emulator.sensor.SensorModel` is the public face.  The model in
math is in the Notes of :mod:`mpitof.emulator.sensor` (with the two derivations
below), :mod:`mpitof.emulator.waveform` and :mod:`mpitof.emulator.fixed_pattern`.
Nothing here checks its arguments: the sensor's public methods do.

Notes
-----
**Bucket phase sign.**  Write ``psi_k = 4 pi f d_k / c0 + phi_sys(f)`` and
``A_k = r t (s0^2/2) Gamma_k c(f)``.  With the ``+ q pi/2`` sign of the sensor's
``lambda_q``,
``cos(0 + psi) = cos psi``, ``cos(pi/2 + psi) = -sin psi``, ``cos(pi + psi) = -cos psi``
and ``cos(3pi/2 + psi) = sin psi``, so the DC cancels in the differences and

.. math::

    (\\lambda_0 - \\lambda_2) + j(\\lambda_3 - \\lambda_1)
      = \\sum_k 2 A_k (\\cos\\psi_k + j \\sin\\psi_k)
      = r\\,t\\,s_0^2\\; h(f) \\sum_k \\Gamma_k\\, e^{+j 4\\pi f d_k / c_0}.

In counts the mean phasor ``z = (m0 - m2) + j (m3 - m1)`` is therefore
``kappa h(f) sum_k Gamma_k exp(+j 4 pi f d_k / c0)`` with the positive scale
``kappa = r t s0^2 / g`` (``SensorModel.phasor_scale``), exactly the project's
phasor convention (paper eq. 4 and 8).  A ``- q pi/2`` sign would conjugate it.

**Noise of the phasor.**  ``m0 - m2`` and ``m3 - m1`` use disjoint buckets, so their
noises are independent, with equal variance
``(lambda_0 + lambda_2) / g^2 + 2 sigma_r^2 + 2/12`` counts², where
``lambda_0 + lambda_2 = 2 r t (sum_k Gamma_k + b)`` does not depend on the
frequency and ``1/12`` is the rounding variance of each bucket.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mpitof.constants import SPEED_OF_LIGHT_M_S
from mpitof.driver.lens import Lens, default_lens
from mpitof.emulator.adc import ADC_MAX_COUNTS, AdcCurve
from mpitof.emulator.fixed_pattern import FixedPattern
from mpitof.emulator.response import SystemResponse
from mpitof.emulator.scene import Scene
from mpitof.emulator.sensor_settings import SensorSettings
from mpitof.emulator.waveform import CorrelationWaveform, sample_buckets

__all__ = ["SceneReturns", "digitize", "mean_electrons", "phasor_noise_variance", "scene_phasors"]


@dataclass(frozen=True, eq=False)
class SceneReturns:
    """A scene's returns, flattened over its ``P = height * width`` pixels.

    Attributes
    ----------
    scene : Scene
        The scene (its ``layer_spread`` gives the interreflection factors).
    depth_m : (K,) float64 ndarray
        Layer depths, ascending.
    velocity_m_s : (K,) float64 ndarray
        Layer velocities along the line of sight.
    gamma : (K, height, width) float64 ndarray
        Return amplitude of each layer at each pixel.
    covered : (K, height, width) bool ndarray
        Where each layer covers.
    gamma_flat : (K, P) float64 ndarray
        ``gamma`` with the pixels flattened (C order).
    dc_relative : (P,) float64 ndarray
        DC level of each pixel per unit signal rate: the returns (with their
        interreflected light) plus the ambient level.
    ray_scale : (P,) float64 ndarray or None
        For a scene rendered in perspective (``geometry = "perspective"``): the range
        along each pixel's ray to a plane at unit distance, so that layer ``k`` is
        at range ``depth_m[k] * ray_scale[p]`` in pixel ``p``.  None: every pixel
        sees each layer at its ``depth_m`` (the layered scenes of the paper).
    """

    scene: Scene
    depth_m: np.ndarray
    velocity_m_s: np.ndarray
    gamma: np.ndarray
    covered: np.ndarray
    gamma_flat: np.ndarray
    dc_relative: np.ndarray
    ray_scale: np.ndarray | None = None

    @classmethod
    def of(cls, scene: Scene, lens: Lens | None = None) -> SceneReturns:
        """The returns of ``scene``; a perspective scene's rays are those of ``lens``
        (default: :func:`~mpitof.driver.lens.default_lens` of the scene's size)."""
        depth, gamma, covered = scene.layer_returns()
        gamma_flat = np.ascontiguousarray(gamma.reshape(depth.size, -1))
        spread = scene.layer_spread(np.zeros(1))
        if spread is None:
            dc_relative = gamma.sum(axis=0).reshape(-1) + scene.ambient
        else:  # interreflected light adds to the level: 1 + beta of each return
            dc_relative = np.tensordot(spread[:, 0].real, gamma, axes=1).reshape(-1) + scene.ambient
        ray_scale = None
        if scene.geometry == "perspective":
            lens = lens or default_lens(scene.width, scene.height)
            ray_scale = lens.range_per_depth(scene.width, scene.height).reshape(-1)
        return cls(scene, depth, scene.layer_velocities(), gamma, covered, gamma_flat, dc_relative, ray_scale)

    def crop(self, window: tuple[int, int, int, int]) -> SceneReturns:
        """The returns of the pixels of ``window`` (x0, x1, y0, y1, half-open) only.

        Every per-pixel value is the full frame's at the same sensor pixel, so a
        frame rendered from the crop is the full frame's crop (but for the noise).
        """
        x0, x1, y0, y1 = window
        gamma = np.ascontiguousarray(self.gamma[:, y0:y1, x0:x1])
        covered = np.ascontiguousarray(self.covered[:, y0:y1, x0:x1])
        height = self.gamma.shape[1]
        width = self.gamma.shape[2]
        dc = self.dc_relative.reshape(height, width)[y0:y1, x0:x1].reshape(-1).copy()
        scale = None if self.ray_scale is None else self.ray_scale.reshape(height, width)[y0:y1, x0:x1].reshape(-1)
        return SceneReturns(
            self.scene, self.depth_m, self.velocity_m_s, gamma, covered,
            np.ascontiguousarray(gamma.reshape(gamma.shape[0], -1)), dc, scale,
        )

    def depth_at(self, time_s: float) -> np.ndarray:
        """(K,) float64 ndarray: the layers' depths at board time ``time_s``, metres."""
        if time_s == 0.0 or not self.velocity_m_s.any():
            return self.depth_m
        return self.depth_m + self.velocity_m_s * time_s

    def returns(self, phase: np.ndarray, frequency_hz: float) -> np.ndarray:
        """(K,) complex phasor of each layer's unit return at ``frequency_hz``
        ((K, P) for the per-pixel phases of a perspective scene)."""
        steering = np.exp(1j * phase)
        spread = self.scene.layer_spread(np.array([frequency_hz]))
        if spread is None:
            return steering
        return steering * (spread[:, 0] if steering.ndim == 1 else spread[:, 0, None])

    def phase(self, frequency_hz: float, time_s: float) -> np.ndarray:
        """Round-trip phase of each layer at ``frequency_hz``: (K,), or (K, P) in perspective."""
        phase = (4.0 * math.pi * frequency_hz / SPEED_OF_LIGHT_M_S) * self.depth_at(time_s)
        return phase if self.ray_scale is None else np.outer(phase, self.ray_scale)

    def mix(self, phase: np.ndarray, frequency_hz: float) -> np.ndarray:
        """(P,) complex ``sum_k Gamma_k exp(j phase_k)`` (with the spread) of each pixel."""
        steering = self.returns(phase, frequency_hz)
        if steering.ndim == 1:
            return steering @ self.gamma_flat
        return np.einsum("kp,kp->p", steering, self.gamma_flat)

    def range_m(self) -> np.ndarray:
        """(K, height, width) range of each layer along each pixel's ray, metres (at power-on)."""
        k, height, width = self.gamma.shape
        if self.ray_scale is None:
            return np.broadcast_to(self.depth_m[:, None, None], (k, height, width)).copy()
        return self.depth_m[:, None, None] * self.ray_scale.reshape(height, width)[None]


def mean_electrons(
    returns: SceneReturns,
    *,
    settings: SensorSettings,
    response: SystemResponse,
    waveform: CorrelationWaveform,
    pattern: FixedPattern,
    frequency_hz: float,
    integration_time_us: float,
    n_buckets: int,
    time_s: float = 0.0,
    phase_shift_rad: float = 0.0,
    temperature_c: float | None = None,
) -> np.ndarray:
    """(N, P) float64 mean photo-electrons of each bucket (arguments already checked).

    ``pattern`` adds each pixel's delay (with its thermal drift at
    ``temperature_c``), gain and tap mismatch; :meth:`FixedPattern.none` adds
    nothing and leaves every value bit for bit as without it.
    """
    s = settings
    scale = s.signal_rate_e_per_s * integration_time_us * 1e-6
    phase = returns.phase(frequency_hz, time_s)
    if phase_shift_rad != 0.0:
        phase = phase + phase_shift_rad
    h = complex(response.h(frequency_hz))
    base = 0.5 * s.modulation_depth**2 * scale
    # The pixel's own delay is common to all its paths: harmonic m sees it m times.
    pixel_phase = pattern.pixel_phase(frequency_hz, temperature_c)
    # Harmonic m shifts by m times the fundamental's phase (waveform Notes); for
    # the sinusoid only m = 1, h * sum_k Gamma_k exp(j phase_k), is rendered.
    first = (base * h) * returns.mix(phase, frequency_hz)
    turn = None if pixel_phase is None else np.exp(1j * pixel_phase)  # exp(j m psi_p), m = 1
    if turn is not None:
        first *= turn
        step = turn * turn
    terms = [(1, first)]
    orders = waveform.harmonics()
    if orders.size > 1:
        coefficients = waveform.coefficients(frequency_hz)
        rotation = h / abs(h) if h != 0 else 1.0
        previous = 1
        for m, c in zip(orders[1:], coefficients[1:], strict=True):
            gain = base * abs(h) * rotation ** int(m) * c
            term = gain * returns.mix(m * phase, m * frequency_hz)
            if turn is not None and pixel_phase is not None:
                # The next odd order's turn is one product away from the last one's.
                turn = turn * step if m == previous + 2 else np.exp(1j * (m * pixel_phase))
                previous = int(m)
                term *= turn
            terms.append((int(m), term))
    electrons = sample_buckets(scale * returns.dc_relative, terms, n_buckets)
    pattern.apply_gains(electrons)
    # |sum of terms| < dc always (s0 <= 1, c(f) <= 1, a triangle's peak is
    # pi^2/8 of its fundamental); guard the last ulp for Poisson.
    np.maximum(electrons, 0.0, out=electrons)
    return electrons


def digitize(
    rng: np.random.Generator,
    mean: np.ndarray,
    settings: SensorSettings,
    pattern: FixedPattern,
    adc: AdcCurve | None,
) -> np.ndarray:
    """(N, P) float64 counts of one exposure: shot and read noise, offsets, ADC.

    Draws ``Poisson(mean)`` electrons, converts them at the readout gain, adds the
    black level, the pixel offsets and the read noise, bends the result with the
    ADC curve (None: linear) and rounds and clips it to 0..65535.
    """
    electrons = rng.poisson(mean)
    counts = electrons * (1.0 / settings.gain_e_per_count)
    counts += settings.offset_counts
    pattern.apply_offsets(counts)
    if settings.read_noise_counts > 0.0:
        counts += rng.normal(0.0, settings.read_noise_counts, size=counts.shape)
    if adc is not None:
        adc.compress(counts)
    np.rint(counts, out=counts)
    np.clip(counts, 0.0, ADC_MAX_COUNTS, out=counts)
    return counts


def scene_phasors(returns: SceneReturns, frequency_hz: np.ndarray, kappa: float) -> np.ndarray:
    """(P, F) complex ``kappa sum_k Gamma_k exp(+j 4 pi f d_k / c)`` (with the spread)."""
    f = frequency_hz
    spread = returns.scene.layer_spread(f)
    if returns.ray_scale is not None:  # per-pixel ranges: one (P, F) term per layer
        w = (4.0 * math.pi / SPEED_OF_LIGHT_M_S) * np.asarray(f, dtype=np.float64)
        z = np.zeros((returns.gamma_flat.shape[1], w.size), dtype=np.complex128)
        for k, depth in enumerate(returns.depth_m):
            term = np.exp(1j * np.outer(depth * returns.ray_scale, w))
            if spread is not None:
                term *= spread[k]
            z += returns.gamma_flat[k][:, None] * term
        z *= kappa
        return z
    steering = np.exp(1j * (4.0 * math.pi / SPEED_OF_LIGHT_M_S) * np.outer(returns.depth_m, f))
    if spread is not None:
        steering *= spread
    z = returns.gamma_flat.T @ steering
    z *= kappa
    return z


def phasor_noise_variance(
    returns: SceneReturns, settings: SensorSettings, pattern: FixedPattern, integration_time_us: float
) -> np.ndarray:
    """(P,) variance of each phasor component, counts squared (module Notes).

    The shot term is the DC level's, scaled by the pixel's mean collection over
    its two taps, ``G_p (1 + tau_p) / 2``, when there is a fixed pattern.
    """
    s = settings
    dc_e = returns.dc_relative * s.signal_rate_e_per_s * integration_time_us * 1e-6
    collection = pattern.mean_collection()
    if collection is not None:
        dc_e = dc_e * collection
    return 2.0 * dc_e / s.gain_e_per_count**2 + 2.0 * s.read_noise_counts**2 + 2.0 / 12.0
