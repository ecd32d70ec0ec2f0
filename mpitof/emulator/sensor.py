"""Sensor physics of the emulated camera: a scene in, 16-bit ADC counts out.

:class:`SensorModel` renders one raw frame, the four correlation buckets of one
modulation frequency, from a :class:`~mpitof.emulator.scene.Scene`.  The output
depends only on the scene, the settings, the seed and the request, so a
retransmitted or re-triggered frame is bit-identical.

Notes
-----
For pixel ``(y, x)``, frequency ``f`` and bucket ``q = 0..3`` the mean number of
photo-electrons is

.. math::

    \\lambda_q = r\\,t\\,\\Bigl[\\sum_k \\Gamma_k + b
        + \\frac{s_0^2}{2} \\sum_k \\Gamma_k\\, c(f)
          \\cos\\bigl(q\\tfrac{\\pi}{2} + \\tfrac{4\\pi f d_k}{c_0} + \\phi_{sys}(f)\\bigr)\\Bigr]

with ``r = signal_rate_e_per_s``, ``t`` the integration time, ``b`` the scene's
ambient level, ``s0 = modulation_depth`` and ``h(f) = c(f) exp(j phi_sys(f))`` the
:class:`~mpitof.emulator.response.SystemResponse`.  The first two terms are the DC
level ``C0`` (each return brings its own unmodulated part, plus the ambient light).
The count is

.. math::

    m_q = \\operatorname{clip}_{[0, 65535]}
          \\operatorname{round}\\bigl(o + N_q / g + \\sigma_r \\xi_q\\bigr),
    \\qquad N_q \\sim \\operatorname{Poisson}(\\lambda_q),\\ \\xi_q \\sim \\mathcal N(0, 1)

with ``o = offset_counts``, ``g = gain_e_per_count`` and ``sigma_r =
read_noise_counts``.

**Correlation waveform.**  The cosine is the ideal sinusoidal correlation (the
default).  With a :class:`~mpitof.emulator.waveform.CorrelationWaveform` of
``correlation="square"`` each bucket also samples the odd harmonics ``m`` of the
band-limited triangle, ``c_m(f) cos(q m pi/2 + m psi_k)`` relative to the cosine;
4-bucket sampling then folds 3, 7, ... into ``z`` as ``exp(-j m psi)`` and 5, 9, ...
as ``exp(+j m psi)`` (Notes of :mod:`mpitof.emulator.waveform`).

**Bucket phase sign.**  Write ``psi_k = 4 pi f d_k / c0 + phi_sys(f)`` and
``A_k = r t (s0^2/2) Gamma_k c(f)``.  With the ``+ q pi/2`` sign above,
``cos(0 + psi) = cos psi``, ``cos(pi/2 + psi) = -sin psi``, ``cos(pi + psi) = -cos psi``
and ``cos(3pi/2 + psi) = sin psi``, so the DC cancels in the differences and

.. math::

    (\\lambda_0 - \\lambda_2) + j(\\lambda_3 - \\lambda_1)
      = \\sum_k 2 A_k (\\cos\\psi_k + j \\sin\\psi_k)
      = r\\,t\\,s_0^2\\; h(f) \\sum_k \\Gamma_k\\, e^{+j 4\\pi f d_k / c_0}.

In counts the mean phasor ``z = (m0 - m2) + j (m3 - m1)`` is therefore
``kappa h(f) sum_k Gamma_k exp(+j 4 pi f d_k / c0)`` with the positive scale
``kappa = r t s0^2 / g`` (:meth:`SensorModel.phasor_scale`), exactly the project's
phasor convention (paper eq. 4 and 8).  A ``- q pi/2`` sign would conjugate it.

**Noise of the phasor.**  ``m0 - m2`` and ``m3 - m1`` use disjoint buckets, so their
noises are independent, with equal variance
``(lambda_0 + lambda_2) / g^2 + 2 sigma_r^2 + 2/12`` counts², where
``lambda_0 + lambda_2 = 2 r t (sum_k Gamma_k + b)`` does not depend on the
frequency and ``1/12`` is the rounding variance of each bucket.

**Defaults.**  ``signal_rate_e_per_s = 5.6e6``, ``gain_e_per_count = 6``,
``offset_counts = 1000``, ``read_noise_counts = 4``, ``modulation_depth = 1``.  At the
paper's 47 ms the brightest pixel of the paper scene peaks near 47,000 counts (about
72 % of the range, nothing saturates) and its weakest return, the wall's lettering
seen through both sheets, keeps a per-frequency SNR ``|a|^2 / E|n|^2`` above 26 dB
at 61 MHz.  The ADC range (65535 counts x 6 e-/count = 393,000 e-) is taken to be
below the pixel's full well, so the ADC is what saturates: from about 1.4 times the
paper's integration time (66 ms) the brightest buckets of the paper scene reach 65535.
"""

from __future__ import annotations

import math

import numpy as np

from mpitof.constants import (
    BUCKETS,
    SPEED_OF_LIGHT_M_S,
)
from mpitof.emulator.response import SystemResponse
from mpitof.emulator.scene import Scene
from mpitof.emulator.sensor_settings import (
    SensorSettings,
    check_buckets,
    check_count,
    check_frequency,
    check_integration,
)
from mpitof.emulator.waveform import CorrelationWaveform, sample_buckets
from mpitof.errors import SettingError

__all__ = ["ADC_MAX_COUNTS", "SensorModel", "SensorSettings"]

#: Largest value of the 16-bit ADC.
ADC_MAX_COUNTS = 65535


class SensorModel:
    """Turns a scene into raw 4-bucket frames of 16-bit counts.

    Parameters
    ----------
    scene : Scene or str
        The scene, or the name or path of a scene file (see
        :meth:`~mpitof.emulator.scene.Scene.load`).
    seed : int, optional
        Seed of the noise; with the request it fixes every frame bit for bit.
    response : SystemResponse, optional
        System response to apply (a property of the camera, not of the scene).
        Defaults to ``SystemResponse()`` (18.56 m cable offset, roll-off, PLL
        errors); the emulated board passes ``SystemResponse.for_board(serial)``.
        Pass ``SystemResponse.none()`` for an ideal camera.
    settings : SensorSettings, optional
        Photometric settings.  Defaults to the scene's ``sensor`` section, or else to
        ``SensorSettings()``.
    waveform : CorrelationWaveform, optional
        Shape of the correlation (a property of the board, like ``response``).
        Defaults to the ideal sinusoid of the module Notes; the emulated board's
        ``correlation=square`` passes ``CorrelationWaveform.for_board(serial,
        "square")``, whose harmonics every bucket samples
        (:mod:`mpitof.emulator.waveform`).

    Attributes
    ----------
    width, height : int
        Frame size in pixels.
    scene : Scene
    response : SystemResponse
    settings : SensorSettings
    waveform : CorrelationWaveform
    depth_m : (K,) float64 ndarray
        Layer depths, ascending.

    Raises
    ------
    SettingError
        If ``seed`` is negative or not an integer.
    ConfigError
        If ``scene`` names a scene file that cannot be loaded.
    """

    def __init__(
        self,
        scene: Scene | str,
        *,
        seed: int = 0,
        response: SystemResponse | None = None,
        settings: SensorSettings | None = None,
        waveform: CorrelationWaveform | None = None,
    ) -> None:
        if isinstance(scene, str):
            scene = Scene.load(scene)
        check_count("seed", seed)
        self.scene: Scene = scene
        self.seed = int(seed)
        self.response: SystemResponse = response or SystemResponse()
        self.settings: SensorSettings = settings or scene.sensor or SensorSettings()
        self.waveform: CorrelationWaveform = waveform or CorrelationWaveform()
        self.width = scene.width
        self.height = scene.height
        depth, gamma, covered = scene.layer_returns()
        self.depth_m = depth
        self.velocity_m_s = scene.layer_velocities()
        self._gamma = gamma
        self._covered = covered
        k_count = depth.size
        self._gamma_flat = np.ascontiguousarray(gamma.reshape(k_count, -1))
        spread = scene.layer_spread(np.zeros(1))
        if spread is None:
            self._dc_relative = gamma.sum(axis=0).reshape(-1) + scene.ambient
        else:  # interreflected light adds to the level: 1 + beta of each return
            self._dc_relative = np.tensordot(spread[:, 0].real, gamma, axes=1).reshape(-1) + scene.ambient

    # -- public API ----------------------------------------------------------------

    def render(
        self,
        frequency_hz: float,
        integration_time_us: float,
        *,
        frequency_index: int,
        exposure_number: int = 0,
        time_s: float = 0.0,
        phase_shift_rad: float = 0.0,
        n_buckets: int = BUCKETS,
    ) -> np.ndarray:
        """One raw frame: the N buckets at one modulation frequency.

        Parameters
        ----------
        frequency_hz : float
            Modulation frequency the board actually synthesized, Hz, in (0, 1e9].
        integration_time_us : float
            Integration time, microseconds, in [1, 1e6].
        frequency_index : int
            Index of the frequency in the sweep (>= 0); it seeds the noise.
        exposure_number : int, optional
            Count of earlier exposures at this request (>= 0); a re-triggered
            exposure passes a new number to get new noise.
        time_s : float, optional
            Board time of the middle of the exposure, seconds (>= 0): where the
            scene's moving layers are (``Layer.velocity_m_s``).
        phase_shift_rad : float, optional
            Delay of the illumination against the reference, as a phase of the
            fundamental (finite): it adds to every path's phase as a longer path
            would, ``m`` times to harmonic ``m``.  The board sets it in steps of
            its PLL's VCO (``docs/protocol.md``); 0 by default.
        n_buckets : int, optional
            Buckets per period, sampled at ``2 pi q / N`` (4 by default, the
            board's ``N``; see :mod:`mpitof.emulator.waveform`).

        Returns
        -------
        buckets : (N, height, width) uint16 ndarray
            Counts ``m_q``, saturating at 65535 (see module Notes).  The noise is
            drawn from ``default_rng([seed, frequency_index, exposure_number,
            round(integration_time_us * 1000)])``.

        Raises
        ------
        SettingError
            If an argument is out of its range.
        """
        check_frequency(frequency_hz)
        check_integration(integration_time_us)
        check_count("frequency_index", frequency_index)
        check_count("exposure_number", exposure_number)
        if not (math.isfinite(time_s) and time_s >= 0.0):
            raise SettingError(f"time_s must be a finite number >= 0, got {time_s!r}")
        if not math.isfinite(phase_shift_rad):
            raise SettingError(f"phase_shift_rad must be a finite number, got {phase_shift_rad!r}")
        check_buckets(n_buckets)
        return self._render(
            float(frequency_hz),
            float(integration_time_us),
            int(frequency_index),
            int(exposure_number),
            float(time_s),
            phase_shift_rad=float(phase_shift_rad),
            n_buckets=int(n_buckets),
        )

    def expected_counts(
        self, frequency_hz: float, integration_time_us: float, *, n_buckets: int = BUCKETS
    ) -> np.ndarray:
        """Noise-free mean of :meth:`render`.

        Parameters
        ----------
        frequency_hz : float
            Modulation frequency, Hz, in (0, 1e9].
        integration_time_us : float
            Integration time, microseconds, in [1, 1e6].
        n_buckets : int, optional
            Buckets per period, sampled at phase offsets ``2 pi q / N`` (default 4,
            what the board sends; other N serve the study of aliasing,
            :mod:`mpitof.emulator.waveform`).

        Returns
        -------
        counts : (N, height, width) float64 ndarray
            ``offset + lambda_q / gain``, before rounding and before saturation (a
            value above 65535 shows how far over range the request is).

        Raises
        ------
        SettingError
            If an argument is out of its range.
        """
        check_frequency(frequency_hz)
        check_integration(integration_time_us)
        electrons = self._mean_electrons(float(frequency_hz), float(integration_time_us), n_buckets)
        counts = self.settings.offset_counts + electrons / self.settings.gain_e_per_count
        return counts.reshape(-1, self.height, self.width)

    def true_components(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth of every pixel: the depth and return amplitude of each layer.

        Returns
        -------
        depth_m : (height, width, K) float64 ndarray
            Depth of layer ``k`` (sorted by depth), NaN where it does not cover.
        amplitude : (height, width, K) float64 ndarray
            Return amplitude ``Gamma_k`` (dimensionless), 0 where it does not cover.
            In counts the phasor of component k is ``phasor_scale(t) * Gamma_k`` times
            ``h(f)``.
        """
        depth = np.where(self._covered, self.depth_m[:, None, None], np.nan)
        return np.moveaxis(depth, 0, -1).copy(), np.moveaxis(self._gamma, 0, -1).copy()

    def phasor_scale(self, integration_time_us: float) -> float:
        """Counts of phasor magnitude per unit of ``Gamma`` (with ``h = 1``).

        Returns ``kappa = signal_rate * t * modulation_depth**2 / gain``.

        Raises
        ------
        SettingError
            If the integration time is outside [1, 1e6] us.
        """
        check_integration(integration_time_us)
        return self._phasor_scale(float(integration_time_us))

    def ideal_phasors(
        self,
        frequency_hz: np.ndarray,
        integration_time_us: float,
        *,
        with_response: bool = True,
    ) -> np.ndarray:
        """Noise-free phasors ``(m0 - m2) + 1j (m3 - m1)`` the solver should see.

        Parameters
        ----------
        frequency_hz : (F,) float ndarray
            Modulation frequencies, Hz, each in (0, 1e9].
        integration_time_us : float
            Integration time, microseconds, in [1, 1e6].
        with_response : bool, optional
            Apply the system response ``h(f)`` (the raw camera's view, default) or
            not (the view after a perfect calibration).

        Returns
        -------
        z : (height, width, F) complex128 ndarray
            ``kappa * h(f) * sum_k Gamma_k exp(+1j 4 pi f d_k / c)`` in counts
            (module Notes); saturation is not modelled here.

        Raises
        ------
        SettingError
            If an argument is out of its range or ``frequency_hz`` is not 1-D.
        """
        f = np.asarray(frequency_hz, dtype=np.float64)
        if f.ndim != 1:
            raise SettingError(f"frequency_hz must be a 1-D array, got shape {f.shape}")
        for value in f:
            check_frequency(value)
        check_integration(integration_time_us)
        steering = np.exp(1j * (4.0 * math.pi / SPEED_OF_LIGHT_M_S) * np.outer(self.depth_m, f))
        spread = self.scene.layer_spread(f)
        if spread is not None:
            steering *= spread
        z = self._gamma_flat.T @ steering  # (H*W, F)
        z *= self._phasor_scale(float(integration_time_us))
        if with_response:
            z *= self.response.h(f)[None, :]
        return z.reshape(self.height, self.width, f.size)

    def noise_sigma(self, frequency_hz: float, integration_time_us: float) -> np.ndarray:
        """Standard deviation of the real (and of the imaginary) part of the phasor noise.

        Parameters
        ----------
        frequency_hz : float
            Modulation frequency, Hz, in (0, 1e9].  The shot noise of a phasor
            component comes from the DC level only, so the result does not depend
            on it; it is taken for symmetry with the other methods.
        integration_time_us : float
            Integration time, microseconds, in [1, 1e6].

        Returns
        -------
        sigma : (height, width) float64 ndarray
            ``sqrt(2 r t (sum_k Gamma_k + b) / g^2 + 2 sigma_r^2 + 2/12)`` counts: shot,
            read and rounding noise (module Notes); valid below saturation.

        Raises
        ------
        SettingError
            If an argument is out of its range.
        """
        check_frequency(frequency_hz)
        check_integration(integration_time_us)
        s = self.settings
        dc_e = self._dc_relative * s.signal_rate_e_per_s * float(integration_time_us) * 1e-6
        variance = 2.0 * dc_e / s.gain_e_per_count**2 + 2.0 * s.read_noise_counts**2 + 2.0 / 12.0
        return np.sqrt(variance).reshape(self.height, self.width)

    # -- private: act without checking ------------------------------------------------

    def _phasor_scale(self, integration_time_us: float) -> float:
        s = self.settings
        return (
            s.signal_rate_e_per_s
            * integration_time_us
            * 1e-6
            * s.modulation_depth**2
            / s.gain_e_per_count
        )

    def depth_at(self, time_s: float) -> np.ndarray:
        """(K,) float64 ndarray: the layers' depths at board time ``time_s``, metres."""
        if time_s == 0.0 or not self.velocity_m_s.any():
            return self.depth_m
        return self.depth_m + self.velocity_m_s * time_s

    def _returns(self, phase: np.ndarray, frequency_hz: float) -> np.ndarray:
        """(K,) complex phasor of each layer's unit return at ``frequency_hz``."""
        steering = np.exp(1j * phase)
        spread = self.scene.layer_spread(np.array([frequency_hz]))
        return steering if spread is None else steering * spread[:, 0]

    def _mean_electrons(
        self,
        frequency_hz: float,
        integration_time_us: float,
        n_buckets: int = BUCKETS,
        *,
        time_s: float = 0.0,
        phase_shift_rad: float = 0.0,
    ) -> np.ndarray:
        """(N, H*W) float64 mean photo-electrons of each bucket."""
        s = self.settings
        scale = s.signal_rate_e_per_s * integration_time_us * 1e-6
        phase = (4.0 * math.pi * frequency_hz / SPEED_OF_LIGHT_M_S) * self.depth_at(time_s)
        if phase_shift_rad != 0.0:
            phase = phase + phase_shift_rad
        h = complex(self.response.h(frequency_hz))
        base = 0.5 * s.modulation_depth**2 * scale
        # Harmonic m shifts by m times the fundamental's phase (waveform Notes); for
        # the sinusoid only m = 1, h * sum_k Gamma_k exp(j phase_k), is rendered.
        terms = [(1, (base * h) * (self._returns(phase, frequency_hz) @ self._gamma_flat))]
        orders = self.waveform.harmonics()
        if orders.size > 1:
            coefficients = self.waveform.coefficients(frequency_hz)
            rotation = h / abs(h) if h != 0 else 1.0
            for m, c in zip(orders[1:], coefficients[1:], strict=True):
                gain = base * abs(h) * rotation ** int(m) * c
                terms.append((int(m), gain * (self._returns(m * phase, m * frequency_hz) @ self._gamma_flat)))
        electrons = sample_buckets(scale * self._dc_relative, terms, n_buckets)
        # |sum of terms| < dc always (s0 <= 1, c(f) <= 1, a triangle's peak is
        # pi^2/8 of its fundamental); guard the last ulp for Poisson.
        np.maximum(electrons, 0.0, out=electrons)
        return electrons

    def _render(
        self,
        frequency_hz: float,
        integration_time_us: float,
        frequency_index: int,
        exposure_number: int,
        time_s: float = 0.0,
        *,
        phase_shift_rad: float = 0.0,
        n_buckets: int = BUCKETS,
    ) -> np.ndarray:
        s = self.settings
        rng = np.random.default_rng(
            [self.seed, frequency_index, exposure_number, round(integration_time_us * 1000)]
        )
        mean = self._mean_electrons(
            frequency_hz, integration_time_us, n_buckets, time_s=time_s, phase_shift_rad=phase_shift_rad
        )
        electrons = rng.poisson(mean)
        counts = electrons * (1.0 / s.gain_e_per_count)
        counts += s.offset_counts
        if s.read_noise_counts > 0.0:
            counts += rng.normal(0.0, s.read_noise_counts, size=counts.shape)
        np.rint(counts, out=counts)
        np.clip(counts, 0.0, ADC_MAX_COUNTS, out=counts)
        return counts.astype(np.uint16).reshape(n_buckets, self.height, self.width)

